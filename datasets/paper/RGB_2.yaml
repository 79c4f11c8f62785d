# Table I of the paper: RGB_2, Trunks and Others, 3000 patches per class, 2500 train / 500 test.
# RGB PiCamera, simulated; the 2-class and the other-class set of this camera share one run.
name: RGB_2
description: "RGB PiCamera; Trunks and Others"
classes: 2
camera: rgb
scene: default
seed: 11
duration_s: 300
per_class: 3000
test_per_class: 500
