"""Readers of logs and datasets, exporters, sinks."""
