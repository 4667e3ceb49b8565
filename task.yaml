# The general task of Section 7.3 (Fig. 14): a cubic spline crossing 12 coregular values, with
# the paper's sub-task sequence R1^S1, R2^C2, R3^C1, ..., R12^C2, R13^T1 and so
# 2 * 3^6 * 5^5 = 4,556,250 homotopy classes.  The paper does not publish its coordinates;
# these waypoints visit the W-sheets 4 3 2 3 4 3 2 1 2 3 4 3 4 in that order.
name: general
description: 12 coregular crossings, the paper's sub-task sequence (4,556,250 classes)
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
