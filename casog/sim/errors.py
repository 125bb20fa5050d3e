"""The simulator's errors, below every module that raises them."""


class PhantomError(ValueError):
    """A phantom that cannot be built: outset/target outside a vessel, not connected, ..."""
