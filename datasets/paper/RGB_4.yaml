# Table I of the paper: RGB_4, Trunks, Sky, Floor and Others, 3000 patches per class, 2500 train / 500 test.
# RGB PiCamera, simulated; the 4-class and the other-class set of this camera share one run.
name: RGB_4
description: "RGB PiCamera; Trunks, Sky, Floor and Others"
classes: 4
camera: rgb
scene: default
seed: 11
duration_s: 300
per_class: 3000
test_per_class: 500
