import pytest

from gridswarm.plant.model import Model
from gridswarm.scenario import load_scenario, resolve_scenario


@pytest.fixture(scope="session")
def ieee69():
    return load_scenario(resolve_scenario("ieee69"))


@pytest.fixture(scope="session")
def ieee69_model(ieee69):
    return Model(ieee69.system)
