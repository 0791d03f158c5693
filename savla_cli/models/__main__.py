"""`python -m savla_cli.models`: trainable parameter counts of both heads, paper and small config."""

from savla_cli.models import SMALL_CPU, GrootHead, HeadConfig, SavlaHead, param_count

PAPER_M = {"savla": 103.3, "groot": 100.8}  # Sec. V: "100.8M ... compared with 103.3M for SAVLA"


def main():
    for name, cfg in (("paper (cond_dim 2048)", HeadConfig()), ("small CPU", SMALL_CPU)):
        s, g = param_count(SavlaHead, cfg), param_count(GrootHead, cfg)
        print(f"{name}: SavlaHead {s / 1e6:.2f} M, GrootHead {g / 1e6:.2f} M (baseline / SAVLA = {g / s:.3f})")
    print(f"paper reports: SAVLA {PAPER_M['savla']} M, budget-matched GR00T {PAPER_M['groot']} M")


if __name__ == "__main__":
    main()
