"""EPC Gen2 reader: command and reply records, streaming blocks, inventory engine."""
