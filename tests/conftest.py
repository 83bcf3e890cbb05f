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


@pytest.fixture
def tiny_datasets(monkeypatch):
    """`fsg-jax train` trains tests/train/tiny_experiment.py's configs on their in-memory toy dataset."""
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "train", "tiny_experiment.py")
    spec = importlib.util.spec_from_file_location("tiny_experiment_cli", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.serve_tiny_datasets(monkeypatch.setattr)
