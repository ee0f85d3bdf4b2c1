import pytest

from ffan_jax.sim import ClothConfig, ClothSim


@pytest.fixture(scope="session")
def sim25():
    sim = ClothSim(ClothConfig(grid=25))
    yield sim
    sim.close()
