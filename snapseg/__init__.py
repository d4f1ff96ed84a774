"""snapseg core: geometry, cameras, tiles, classes, the dataset format, the synthetic city and the
neural mapper. The stage packages (rasterize, pretrain, localize, finetune) build on it, and the core's
lower layers import none of them. `snapseg.app` (the command line, the Python API, the demo) is the
application layer on top: the only code in snapseg that names a stage."""

__version__ = "0.1.0"
