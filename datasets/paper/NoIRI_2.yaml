# Table I of the paper: NoIRI_2, Trunks and Others, 3000 patches per class, 2500 train / 500 test.
# PiCamera NoIR without filter, simulated; the 2-class and the other-class set of this camera share one run.
name: NoIRI_2
description: "PiCamera NoIR without filter; Trunks and Others"
classes: 2
camera: noir
scene: default
seed: 12
duration_s: 300
per_class: 3000
test_per_class: 500
