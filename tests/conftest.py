"""Session-wide setup for every test folder."""


def pytest_sessionstart(session):
    # A-LIX's C++ kernel (casog/kernels) takes about a minute to build on a cold cache: build it once here,
    # before any test waits on a training job with a timeout, rather than inside the first such job.
    from casog.kernels import alix_shift_kernel

    alix_shift_kernel()
