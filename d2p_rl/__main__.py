"""``python -m d2p_rl`` (and ``torchrun -m d2p_rl``) runs the CLI."""

from d2p_rl.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
