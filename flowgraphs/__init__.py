"""Flowgraphs: plain functions that assemble pipelines; each protocol module is used by `sdr-reader process`."""
