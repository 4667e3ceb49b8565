# Task 3 (Section 7.2.3): a sub-task inside the outer W-sheet 4 (one manifold) that starts and
# ends exactly on the coregular circle r = 7/15.  Same structure as Fig. 7: 10 homotopy classes.
name: task3
description: one C1 sub-task between two points on the coregular circle r = 7/15
robot: paper-3r
path:
  waypoints: [["7/15", 0], [0.50, 0.42], [0, "7/15"]]
