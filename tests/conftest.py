import pytest

import softforce as sf


@pytest.fixture
def see_cfg():
    return sf.ControllerConfig.see_paper()


@pytest.fixture
def sfa_cfg():
    return sf.ControllerConfig.sfa_paper()
