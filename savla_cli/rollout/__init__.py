"""Closed-loop LIBERO episodes, the parts `stages/evaluate.py` composes (its docstring states the
protocol): the episode plan, shards and init states (`episodes`), the front end a head was
trained on against the one an eval feeds (`frontends`), running episodes in one process or many
(`runner`), and the episode records and their profile (`records`). The stage owns the options,
the params and the artifact.
"""
