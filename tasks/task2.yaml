# Task 2 (Section 7.2.2): two crossings of r = 7/15 with W-sheet 3 (two manifolds) between them;
# the path extends into W-sheet 4 on both sides.  Same structure as Fig. 6: 6 homotopy classes.
name: task2
description: two crossings with two self-motion manifolds between them
robot: paper-3r
path:
  waypoints: [[0.62, -0.10], [0.42, 0.10], [0.25, 0.32], [0.05, 0.60]]
