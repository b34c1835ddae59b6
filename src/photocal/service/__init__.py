"""The calibration service: ``photocal serve`` (HTTP API, a page, worker processes)."""
