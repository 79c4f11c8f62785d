# Table I of the paper: NoIRF_4, Trunks, Sky, Floor and Others, 3000 patches per class, 2500 train / 500 test.
# PiCamera NoIR with the blue (NDVI) filter, simulated; the 4-class and the other-class set of this camera share one run.
name: NoIRF_4
description: "PiCamera NoIR with the blue (NDVI) filter; Trunks, Sky, Floor and Others"
classes: 4
camera: noir-filter
scene: default
seed: 13
duration_s: 300
per_class: 3000
test_per_class: 500
