"""Experiment plans: the plan runner (`runner`: one TOML file expanded into the stage commands of a
whole experiment, run in order, its state and logs kept in the store) and the plans that ship
inside the package (`quickstart.toml`, package data).
"""
