"""Backscatter sensor tags: profiles, deployments, decoders and records."""
