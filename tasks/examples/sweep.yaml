# A sweep across the paper arm's workspace, without joint limits: beside sweep-limited.yaml,
# whose limits change which class is optimal.
name: sweep
description: a workspace sweep crossing the inner coregular circle twice, no joint limits
robot: paper-3r
path:
  waypoints: [[0.55, 0.1], [0.2, 0.45], [-0.3, 0.35], [-0.5, -0.1]]
