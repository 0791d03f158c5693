"""The closed-loop policy of the paper and its parts: the policy (`closed_loop`: canonicalizer ->
canonical view -> frozen backbone -> head), the canonicalization front end it shares with cache-
features (`frontend`), the per-head normalization of typed states and actions (`normalize`), the
files of a trained head (`heads_io`) and the treatments of what the warp leaves out
(`treatments`). It assembles models, backbones and the canonicalizer; it knows nothing of the
store layout or of the simulator.
"""
