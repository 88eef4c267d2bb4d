"""Data: synthetic scenes, real-data sources, augmentation."""
