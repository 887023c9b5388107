import signal

import pytest

import softforce as sf

# A shell that starts the suite in the background without job control (`cmd &` in a script,
# or under nohup) hands it SIGINT ignored, and every process it starts inherits that: the
# Ctrl-C tests would then see a robot that cannot be interrupted. Python's own handler back
# (not SIG_IGN) also lets the children start with the default.
signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def see_cfg():
    return sf.ControllerConfig.see_paper()


@pytest.fixture
def sfa_cfg():
    return sf.ControllerConfig.sfa_paper()
