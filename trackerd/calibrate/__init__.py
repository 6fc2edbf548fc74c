"""Calibration of the rig from checkerboard or ChArUco images (``trackerd calib intrinsics | extrinsics |
check``): board specifications and detection (:mod:`.boards`), the views of each camera (:mod:`.views`),
intrinsics (:mod:`.intrinsics`), extrinsics by bundle adjustment (:mod:`.extrinsics`), reprojection
figures (:mod:`.report`), the runs behind the commands (:mod:`.pipeline`) and boards rendered through
known cameras for testing (:mod:`.synthetic`). See docs/calibration.md."""
