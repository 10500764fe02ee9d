"""Estimates beyond the diffuse texture (``estimator.*``): rough, documented heuristics drawn
from the aligned frames, never measurements.

``roughness`` is ``estimator.roughness``: how widely the specular highlight spreads across the
views, as a 0..1 roughness-like map (``roughness.png``) and a median for material.gltf."""
