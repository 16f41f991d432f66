"""Trainers: SimCLR pretext, SeaFeats and (ml.training.seaclip) SeaCLIP.

Every trainer is a library function with a progress callback. What they share is in
small modules beside them: ``progress`` (reports), ``runtime`` (device, precision,
threads, seeds), ``state`` and ``checkpoint`` (the epoch loop and its checkpoints),
``provenance`` (what a bundle records of its run), ``initial`` (the starting model) and
``config`` (each trainer's settings).
"""
