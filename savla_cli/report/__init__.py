"""Reporting: success-rate statistics and their intervals (`stats`) and the figures (`plots`) that
eval, fit-head, fit-canon and report draw; and what `stages/report.py` composes: eval rows by
method and their labels (`methods`), paired comparisons (`comparisons`), checkpoint screening
(`screening`) and the paper's tables (`tables`).
"""
