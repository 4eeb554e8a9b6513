"""Scenario model, loaders, extraction and augmentation."""
