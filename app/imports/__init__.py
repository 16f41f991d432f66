"""Bulk import of DeepSeagrass-style folder trees (CLI) and zip archives (API)."""
