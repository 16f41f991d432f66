"""The tables the web UI shows but does not own: default classes, prompts, palette, grid
limits and metadata columns, served from their one definition."""
