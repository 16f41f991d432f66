"""Trainers: SimCLR pretext, SeaFeats and (ml.training.seaclip) SeaCLIP.

Every trainer is a library function with a progress callback; ``ml.training.common``
holds what they share (progress, cancellation, seeding, checkpoints, provenance).
"""
