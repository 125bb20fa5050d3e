"""Command-line command groups; each module exposes ``register(app)``. Heavy imports stay inside the
command functions so that ``casog --help`` is instant."""
