"""Alignment: one homography per frame onto the reference view (``matcher.*``, ``aligner.*``).

``matcher`` detects and matches features (SIFT, ORB, AKAZE) and fits a homography per frame;
``polish`` refines it by optical flow; ``ecc`` refines it by ECC on the plane (``aligner.refine_ecc``)
and holds the guided matcher (``matcher.guided``)."""
