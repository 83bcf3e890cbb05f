import os

import pytest

# Tests run on 2 CPU cores; keep XLA from spawning more threads than that and from grabbing all memory.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")

# The test program opts in to the malloc settings the CLI uses (importing fsg_jax never applies them).
from fsg_jax import malloc_tuning  # noqa: E402

malloc_tuning.apply_if_enabled()


@pytest.fixture(scope="session")
def fixture_root(tmp_path_factory):
    """The tiny GraspNet-format fixture (fsg_jax.data.fixture), written once per test session."""
    from fsg_jax.data.fixture import write_fixture

    root = tmp_path_factory.mktemp("graspnet_fixture")
    info = write_fixture(str(root))
    return str(root), info
