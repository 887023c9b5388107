"""The simulated robot is as hard as the paper's: the paper's algorithm (its configuration and
its procedures) run on the default robots lands within 0.67x..1.5x of every headline figure the
paper gives, with the paper's signature (error growing with |demand|, a transmission that is
highly nonlinear below 2.5 ml, no fault in any step), and on drawn robots it is not kinder.
Each target is measured against the simulated force sensor (the true force), never against the
estimator's own output (``softforce.experiments.fidelity``)."""

from __future__ import annotations

import numpy as np
import pytest

from softforce.experiments import fidelity


@pytest.fixture(scope="module")
def default_targets() -> dict[str, fidelity.Target]:
    return {t.name: t for t in fidelity.measure(seed=1, variation=0.0)}


def test_the_listed_names_are_the_measured_targets(default_targets):
    """The parametrisation below lists ``fidelity.target_names()`` at collection, for free:
    they must be exactly the targets ``measure`` gives."""
    assert list(default_targets) == fidelity.target_names()


@pytest.mark.parametrize("name", fidelity.target_names())
def test_the_default_robots_meet_the_fidelity_target(name, default_targets):
    target = default_targets[name]
    assert target.ok, (
        f"{name}: ours {target.ours:.3g} {target.unit}, paper {target.paper}: {target.rule}"
    )


@pytest.mark.slow
@pytest.mark.parametrize("seed", [21, 22, 23])
def test_drawn_robots_are_not_kinder_than_the_papers(seed):
    """Robots drawn within +/- 25 % of every physical parameter, run with the paper's
    configuration (made for the paper's robot, not for them): the median of ours/paper over the
    headline figures is at least 0.9 (they are at least as hard as the paper's robot, most are
    harder), and still no step of Tables II-V faults."""
    targets = fidelity.measure(seed=seed, variation=0.25)
    ratios = [
        t.ratio
        for t in targets
        if t.rule.startswith("within") and t.ratio is not None and "transmission mean" not in t.name
    ]
    assert len(ratios) > 20
    assert np.median(ratios) >= 0.9, sorted(ratios)
    faults = next(t for t in targets if t.name == "Tables II-V steps without a fault")
    assert faults.ok, faults.rule
