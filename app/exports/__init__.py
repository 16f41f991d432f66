"""Exports: cells, labels, cover, COCO, CoralNet points and GeoJSON."""
