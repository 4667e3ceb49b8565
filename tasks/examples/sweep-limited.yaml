# sweep.yaml with the elbow and the wrist limited to ±150° (q2, q3 ∈ [-5/6 π, 5/6 π]): the
# limits cut every self-motion manifold into arcs, 4 of the 6 classes remain, and the
# optimum moves to another class (bb run on both, or the README's joint-limits section).
name: sweep-limited
description: a workspace sweep with the elbow and wrist limited to ±150°
robot:
  links: [6/15, 5/15, 4/15]
  limits: [null, [-5/6 pi, 5/6 pi], [-5/6 pi, 5/6 pi]]
path:
  waypoints: [[0.55, 0.1], [0.2, 0.45], [-0.3, 0.35], [-0.5, -0.1]]
