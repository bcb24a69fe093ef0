%YAML 1.2
---
# seed paper 000 Tables I and II, right camera (640x480); rms = the paper's reported 0.7197 px
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1028., 0., 319.5, 0., 1028., 239.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.24429999999999999, 0.81920000000000004, 0., 0., 0. ]
rms: 0.71970000000000001
