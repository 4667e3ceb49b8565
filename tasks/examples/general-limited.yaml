# The general task of Section 7.3 (Fig. 14) inside joint limits: q2 ∈ [-4/5 π, 6/7 π] and
# q3 ∈ [-2/3 π, π] cut every self-motion manifold into arcs, so of its 4,556,250 homotopy
# classes 12 remain (bb roadmap lists the 8 limit events). The unlimited task: tasks/general.yaml.
name: general-limited
description: the general task inside joint limits that cut every self-motion manifold into arcs
robot:
  links: [6/15, 5/15, 4/15]
  limits: [null, [-4/5 pi, 6/7 pi], [-2/3 pi, pi]]
path:
  waypoints:
    - [0.600, -0.280]
    - [0.399, 0.031]
    - [0.229, 0.143]
    - [0.204, 0.344]
    - [0.034, 0.599]
    - [-0.164, 0.365]
    - [-0.211, 0.168]
    - [-0.118, 0.023]
    - [-0.259, -0.076]
    - [-0.289, -0.277]
    - [-0.194, -0.568]
    - [0.060, -0.396]
    - [0.420, -0.520]
