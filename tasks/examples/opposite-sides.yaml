# Links [1, 1.2, 0.5]: on 0.7 < r < 1.7 no two adjacent sides of the four-bar keep one
# orientation at both circles; links 1 and 3 held antiparallel give the connection paths
# (README, "Connection paths by a general rule").  bb refused this arm before.
name: opposite-sides
robot: {links: [1, 1.2, 0.5], weights: [1, 0.6, 0.3]}
path:
  waypoints: [[0.5, 0.1], [1.2, 0.6], [2.05, 0.4], [1.3, -0.5], [0.45, -0.2]]
