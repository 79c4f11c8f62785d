# Table I of the paper: NoIRI_4, Trunks, Sky, Floor and Others, 3000 patches per class, 2500 train / 500 test.
# PiCamera NoIR without filter, simulated; the 4-class and the other-class set of this camera share one run.
name: NoIRI_4
description: "PiCamera NoIR without filter; Trunks, Sky, Floor and Others"
classes: 4
camera: noir
scene: default
seed: 12
duration_s: 300
per_class: 3000
test_per_class: 500
