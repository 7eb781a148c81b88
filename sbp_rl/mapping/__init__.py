"""Offline mapping pipeline: scans, (x, y) datasets, map fitting, map files and queries."""
