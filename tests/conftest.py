import os

# Before anything imports torch: idle OpenMP workers must sleep, not spin (see btftorch.app).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: compiles kernels")
