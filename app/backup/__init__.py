"""Backups and restores of a whole installation (``seagrass backup`` / ``restore``)."""
