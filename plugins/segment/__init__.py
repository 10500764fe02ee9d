"""Segmentation: the material's mask in the composite (``segmenter.*``)."""
