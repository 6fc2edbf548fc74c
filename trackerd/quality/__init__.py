"""Quality without ground truth: a tracked recording measured against what its own views show.

* :mod:`trackerd.quality.keypoints` -- 2D keypoint detectors behind one interface
  (:class:`~trackerd.quality.keypoints.KeypointDetector`): MediaPipe Pose (the optional extra
  ``trackerd[keypoints]``; its weights ship inside the wheel) and the projected ground truth of a
  synthetic recording; their outputs cached per recording.
* :mod:`trackerd.quality.views` -- the measures (``trackerd eval --views``): IoU of the projected
  model with the silhouette per camera and frame, reprojection of the tracked joints against the
  detector (median pixel distance, PCK), joint jitter, bone-length constancy, limbs lost, and the
  distance to a triangulation of the detector's keypoints.

These are evaluation tools; the tracker never reads them.
"""
