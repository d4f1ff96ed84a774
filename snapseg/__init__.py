"""snapseg core: geometry, cameras, tiles, classes, the dataset format, the synthetic city and the
neural mapper. Stage packages (rasterize, pretrain, finetune) build on it; it imports none of them."""

__version__ = "0.1.0"
