"""stepsight perception: one depth frame and the leg's pose in, the obstacle the swing controller needs out.

Stages, one module each, in pipeline order: :mod:`~perception.camera` (intrinsics, deprojection),
:mod:`~perception.transform` (camera to world frame O), :mod:`~perception.crop`,
:mod:`~perception.project` (sagittal plane), :mod:`~perception.keypoints` (K-means elevation map),
:mod:`~perception.obstacle` (z_m, x_c), :mod:`~perception.capture` (late-stance trigger);
:mod:`~perception.pipeline` chains them. ``perception`` never imports ``control``.
"""

__version__ = "0.1.0"
