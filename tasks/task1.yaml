# Task 1 (Section 7.2.1): one coregular crossing (r = 7/15), from W-sheet 4 (one self-motion
# manifold) into W-sheet 3 (two manifolds, elbow up and elbow down).  Fig. 4 / Fig. 11.
name: task1
description: one crossing from a 1-manifold sheet into a 2-manifold sheet
robot: paper-3r
path:
  waypoints: [[0.62, 0.05], [0.52, 0.22], [0.36, 0.28]]
