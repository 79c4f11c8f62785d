# Not one of the paper's datasets: patches for the frame detector, with hard negatives
# (windows half a window beside a trunk, labelled others) so that the SVM fires only on windows
# centred on a trunk. Same scene and camera as RGB_4, another seed.
name: RGB_4_detector
description: "RGB; Trunks, Sky, Floor and Others, with hard negatives beside the trunks"
classes: 4
camera: rgb
scene: default
seed: 21
duration_s: 300
per_class: 3000
test_per_class: 500
hard_negatives: true
