# A 4R pose task whose tool turns as it moves: one orientation per waypoint, splined like the
# position (README, "Pose tasks: a 4R arm and its wrist").  Unit weights on the four joints.
name: varying-orientation
robot: {links: [0.4, 0.35, 0.25, 0.1], weights: [1, 1, 1, 1]}
path:
  waypoints: [[0.62, -0.10], [0.50, 0.12], [0.30, 0.30], [0.12, 0.42]]
  orientation: [-0.6, 0.0, 0.7, 1.2]
