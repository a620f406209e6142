"""Training: the config, the trainer, its losses, mining and batches, augmentation, the
decoded-image cache and the pair tables."""
