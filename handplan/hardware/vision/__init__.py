"""The real hand's eyes: camera frames and intrinsics (`camera`), the ArUco marker layout
(`marker_layout`), object and finger pose from markers (`markers`), the pose-source seam (`pose`)
and a pose source read in its own thread (`pose_reader`)."""
