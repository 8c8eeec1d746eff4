"""Mental training: determinism, a frozen world model, counts, and what imagery buys."""

import pytest
import torch

import torchmi as tm
from torchmi.training.experiments import chi_for_share, format_table, summarise


def _pipeline(chi=20, cycles=2, world_model="graybox", imagined_world=None, eta=10, **kw):
    physics = tm.BallPhysics()
    task = tm.CatchingTask(tm.default_arm(), physics)
    if isinstance(world_model, str):
        world_model = tm.WorldModel(kind=world_model, seed=0)
    return tm.MentalTraining(task, tm.catching_momp(), world_model=world_model, eta=eta,
                             chi=chi, cycles=cycles, n_eval=150, fit_iter=5,
                             imagined_world=imagined_world, **kw)


def test_run_is_deterministic_with_a_seed():
    h1 = _pipeline().run(seed=3)
    h2 = _pipeline().run(seed=3)
    assert repr(h1.rows()) == repr(h2.rows())          # repr: NaN fields compare equal
    h3 = _pipeline().run(seed=4)
    assert repr(h1.rows()) != repr(h3.rows())


def test_counts_add_up():
    hist = _pipeline(chi=15, cycles=3, eta=5, adapt_ratio=False).run(seed=0)
    assert hist.column("physical_throws") == [5, 10, 15]
    assert hist.column("imagined_throws") == [15, 30, 45]
    for rec in hist.cycles:
        assert 0.0 <= rec.eval_success <= 1.0
        assert rec.world_model_error == rec.world_model_error        # fitted: not NaN


def test_mental_phase_changes_only_the_momp():
    mt = _pipeline()
    g = torch.Generator().manual_seed(0)
    mt._practice(mt.task, 10, g, 1.0, store=True)
    mind, _ = mt.capture(g)
    wm_before = {k: v.clone() for k, v in mind.state_dict().items()}
    momp_before = {k: v.clone() for k, v in mt.momp.state_dict().items()}
    mt._imagine(mind, 20, g)
    after = mind.state_dict()
    assert all(torch.equal(wm_before[k], after[k]) for k in wm_before)   # bit-identical
    assert not all(torch.equal(momp_before[k], v) for k, v in mt.momp.state_dict().items())
    assert not any(p.requires_grad for p in mind.world_model.parameters())


def test_a_world_model_that_changes_during_imagery_is_refused():
    class Leaky(tm.Imagination):
        def throw(self, n, generator=None):
            with torch.no_grad():
                self.means.add_(1e-3)                  # the imagined world drifts
            return super().throw(n, generator=generator)

    mt = _pipeline()
    g = torch.Generator().manual_seed(0)
    mt._practice(mt.task, 10, g, 1.0, store=True)
    mind, _ = mt.capture(g)
    leaky = Leaky(mind.world_model, tm.concat_throws(mt.flights), dt=0.01, duration=1.5)
    with pytest.raises(RuntimeError, match="changed the world model"):
        mt._imagine(leaky, 10, g)


def test_perfect_imagination_improves_physical_success_on_a_small_budget():
    physics = tm.BallPhysics()
    gains = []
    for seed in (0, 1):
        base = _pipeline(chi=0, cycles=2, world_model=None).run(seed=seed)
        mental = _pipeline(chi=90, cycles=2, world_model=None, imagined_world=physics).run(
            seed=seed)
        gains.append(mental.final_success - base.final_success)
    assert sum(gains) / len(gains) > 0.03, gains


def test_validation_detects_a_misspecified_world_model():
    # no drag, gravity 10% off: in this world the parabola predicts perfectly, so imagined
    # rewards are far above what the same robot gets physically
    wrong = tm.WorldModel(kind="ballistic", gravity=1.1 * 9.81, drag=0.0)
    mt = _pipeline(chi=90, cycles=3, world_model=wrong, divergence_threshold=0.2)
    hist = mt.run(seed=0)
    assert any(hist.column("diverged"))
    first = hist.column("diverged").index(True)
    assert hist.cycles[first].chi == 45                 # shifted back toward physical practice
    chis = hist.column("chi")                           # the counts follow the adapted chi
    assert hist.column("imagined_throws") == [sum(chis[:i + 1]) for i in range(len(chis))]


def test_experiment_helpers():
    assert chi_for_share(10, 0.0) == 0
    assert chi_for_share(10, 0.75) == 30
    assert chi_for_share(10, 0.95) == 190
    with pytest.raises(ValueError, match="share"):
        chi_for_share(10, 1.0)
    rows = [{"imagery_share": 0.5, "physical_budget": 10, "seed": s, "success": v}
            for s, v in enumerate((0.4, 0.6))]
    summary = summarise(rows)
    assert summary[0]["mean"] == pytest.approx(0.5) and summary[0]["n"] == 2
    assert "50%" in format_table(summary)


def test_bad_arguments_are_named():
    task = tm.CatchingTask(tm.default_arm(), tm.BallPhysics())
    with pytest.raises(TypeError, match="momp"):
        tm.MentalTraining(task, "nope")
    with pytest.raises(ValueError, match="world_model"):
        tm.MentalTraining(task, tm.catching_momp(), world_model=None, chi=5)
    with pytest.raises(ValueError, match="eta"):
        tm.MentalTraining(task, tm.catching_momp(), eta=-1)
