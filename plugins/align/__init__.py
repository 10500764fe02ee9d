"""Alignment: one homography per frame onto the reference view (``matcher.*``, ``aligner.*``).

``features`` detects and matches features (SIFT, ORB, AKAZE) and fits a homography per frame;
``matcher`` holds the matcher stages; ``polish`` refines a homography by optical flow; ``ecc``
refines it by ECC on the sample (``aligner.refine_ecc``); ``guided`` is the orientation-guarded
SIFT matcher (``matcher.guided``)."""
