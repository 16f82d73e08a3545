"""sdr-reader: an open software reader for UHF backscatter on commodity SDRs.

Layers (see README "Architecture"):

* ``dsp``        pure numpy/scipy kernels, imports nothing from the application;
* ``drivers``    sample sources and sinks: SigMF/raw files, simulator, SoapySDR, UHD, MAVLink;
* ``sdr_reader`` runtime (chunks, blocks, scheduler), records, storage, CLI, localization;
* ``flowgraphs`` plain functions that assemble pipelines from blocks.
"""

__version__ = "0.1.0"
