"""Light argparse definitions of the CLI's commands, one module per product area.

Each module exposes ``register(sub, bench_sub)`` and sets ``func`` on every parser it adds;
a handler imports heavy modules inside itself only.
"""
