"""Geometry shared by the simulator, the canonicalizer, the features and the policy, one module per
kind: 3-D rotations and the project's conventions for them (`rotations`: `v @ R.T`, quaternions
x-y-z-w, axis-angle vectors), and how a rotation acts on LIBERO's raw states and actions and on
their typed form of the paper's Sec. IV-A (`state_action`). The canonicalizer's plane
homographies are `savla_cli.canon.homography`. numpy only: nothing here knows torch models, the
simulator or the store.
"""
