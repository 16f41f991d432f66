"""Pure PyTorch library for weakly supervised coarse seagrass segmentation.

Nothing here imports the web service or the job queue: it can be used alone from the
``seagrass`` CLI or a notebook.
"""
