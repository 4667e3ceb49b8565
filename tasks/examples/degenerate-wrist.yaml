# The Kazerounian wrist links [7, 7, 4] (l1 = l2: two coregular radii at r = 4) on a path that
# stays off r = 4 and crosses r = 10 twice: planned like any arm (README, "Degenerate link sets").
name: degenerate-wrist
robot: {links: [7, 7, 4], weights: [1, 1, 1]}
path:
  waypoints: [[5.5, 1.0], [8.0, 4.0], [10.5, 2.5], [9.0, -2.0], [6.0, -1.0]]
