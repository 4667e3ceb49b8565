# tasks/general.yaml's path twice: 24 coregular crossings, 5.2·10^13 homotopy classes (issue #13's
# scaling task; benchmarks/scaling.py makes the same path as crossings-24).  The second round
# starts where the first ends, in the outer sheet, so the seam adds no crossing.
name: general-twice
description: the general path twice, 24 coregular crossings (51,898,535,156,250 classes)
robot: paper-3r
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
