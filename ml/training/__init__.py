"""Trainers: SimCLR pretext, SeaFeats and (ml.training.seaclip) SeaCLIP.

Every trainer is a library function with a progress callback. What they share is in
small modules beside them: ``progress`` (reports), ``runtime`` (device, precision,
threads, seeds), ``state`` and ``checkpoint`` (the epoch loop and its checkpoints),
``provenance`` (what a bundle records of its run), ``initial`` (the starting model) and
``config`` (each trainer's settings). ``seafeats_labels`` is how SeaFeats pseudo-labels
cells from class templates.

Each trainer reads the same way: a ``train_*`` function loads the data and builds the
model, optimiser and run record, hands one epoch's function to ``checkpoint.run_epochs``
(for SeaFeats and SeaCLIP the ``run_epoch`` of an object holding the run's data and
model), then records provenance and saves the bundle.
"""
