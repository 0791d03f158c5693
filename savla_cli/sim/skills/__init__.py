"""Scripted skills, one module each, all driving `control.Controller` on privileged poses:
`pick_place` (grasp, carry, release), `drawer` (pull a drawer open by its handle, push it shut),
`push` (slide an object the hand cannot grasp into a table region), `insert` (carry an object
by its handle into an enclosure through its open side), `knob` (turn a stove knob), `door` (push
a hinged door shut).
Each reaches one BDDL sub-goal; `savla_cli.sim.expert` plans and sequences them."""
