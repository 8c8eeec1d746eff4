"""Bad input at every public constructor and method of ``torchmi``: a clear error, never garbage.

Each case calls one public callable (re-exported from ``torchmi/__init__.py``) with valid
arguments except one, which gets a bad value of its kind (NaN, Inf, a negative or zero size, a
string, a tensor where a float is expected, a wrong shape, empty data, an object that is not a
generator...). The call must raise a ``TypeError``/``ValueError`` (torchmi's errors subclass
them) whose message names that argument, within a time limit (no hang). Values that torchmi
documents as accepted (a 0-d tensor for a float, a numpy integer for an int) are checked to give
the same result as the plain number.
"""

from __future__ import annotations

import math
import signal
from contextlib import contextmanager

import numpy as np
import pytest
import torch

import torchmi as tm
from torchmi.dmp.examples import minimum_jerk_demo
from torchmi.moe.datasets import sine_data

NAN, INF = float("nan"), float("inf")


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ----------------------------------------------------------------------------- bad values by kind
def _scalar_bad() -> list:
    return [NAN, INF, -INF, "1.0", torch.tensor(NAN), torch.tensor([1.0, 2.0]), [1.0], object()]


KINDS = {
    "pos": lambda: [*_scalar_bad(), -1.0, 0.0],          # a finite number > 0
    "nonneg": lambda: [*_scalar_bad(), -1.0],            # a finite number >= 0
    "finite": lambda: _scalar_bad(),                     # any finite number
    "int1": lambda: [0, -1, 2.5, "3", NAN, None, torch.tensor([1, 2])],   # an int >= 1
    "int0": lambda: [-1, 2.5, "3", NAN, None],           # an int >= 0
    "gen": lambda: [0, 42, "seed", 1.5, np.random.default_rng(0)],
    "choice": lambda: ["bogus", 3, None],
    "prob": lambda: [*_scalar_bad(), -0.1, 1.5],         # a fraction in (0, 1)
}


def tensor_bad(shape: tuple[int, ...]) -> list:
    """Bad tensors for an argument whose valid shape is ``shape``."""
    good = torch.rand(shape)
    nan, inf = good.clone(), good.clone()
    nan.view(-1)[0] = NAN
    inf.view(-1)[-1] = INF
    out = [nan, inf, "abc", object(), torch.rand(*shape[:-1], shape[-1] + 1),
           torch.zeros(*shape, dtype=torch.complex64)]
    if len(shape) > 1:
        out.append(torch.rand(shape[-1] + 7))              # wrong number of dimensions
    return out


CASES: list[tuple[str, object, str]] = []


def spec(label: str, fn, valid: dict, **kinds) -> None:
    """Register ``fn(**valid)`` once for each bad value of each argument in ``kinds``.

    ``kinds[arg]`` is a name in :data:`KINDS`, a shape tuple (bad tensors of it) or a list of
    bad values."""
    CASES.append((f"{label}[valid]", lambda: fn(**valid), ""))
    for arg, kind in kinds.items():
        if isinstance(kind, str):
            values = KINDS[kind]()
        elif isinstance(kind, tuple):
            values = tensor_bad(kind)
        else:
            values = kind
        for i, value in enumerate(values):
            def call(arg=arg, value=value):
                return fn(**{**valid, arg: value})
            CASES.append((f"{label}[{arg}={_short(value)}#{i}]", call, arg))


def _short(value) -> str:
    if isinstance(value, torch.Tensor):
        return f"tensor{tuple(value.shape)}"
    return type(value).__name__ if not isinstance(value, int | float | str) else repr(value)


# ----------------------------------------------------------------------------- fixtures (lazy)
_CACHE: dict[str, object] = {}


def cached(name: str, make):
    if name not in _CACHE:
        _CACHE[name] = make()
    return _CACHE[name]


def balls():
    return cached("balls", lambda: tm.BallPhysics().throw(6, generator=gen(0)))


def world_model():
    return cached("wm", lambda: tm.load("world_recorded"))


def sine():
    return cached("sine", lambda: sine_data(60, generator=gen(1)))


def arm():
    return tm.default_arm()


def momp():
    return tm.catching_momp()


def task(**kw):
    return tm.CatchingTask(arm(), tm.BallPhysics(), **kw)


def moe(**kw):
    return tm.MixtureOfExperts(**{"in_dim": 1, "out_dim": 1, "n_experts": 3, **kw})


def dmp():
    t, y = minimum_jerk_demo(T=200)
    return tm.DMP(2, 10).imitate(y, dt=float(t[1] - t[0]))


# ----------------------------------------------------------------------------- torchmi.world
spec("BallPhysics", tm.BallPhysics, {},
     gravity=[NAN, INF, -1.0, "g", [1.0, 2.0], [NAN, 0.0, -9.8], torch.tensor(NAN), object()],
     drag="nonneg", spin=[NAN, "s", [1.0, 2.0], torch.tensor([NAN, 0.0, 0.0])],
     noise_std="nonneg", dt="pos", duration="pos", floor=[NAN, INF, "f"], substeps="int1",
     release=[3, "aimed"], dtype=[3, "float64x"])
spec("BallPhysics.throw", lambda **kw: tm.BallPhysics().throw(**kw), {"n": 3},
     n="int1", generator="gen")
spec("BallPhysics.fly", lambda **kw: tm.BallPhysics().fly(**kw),
     {"state0": torch.tensor([[0.0, 3.0, 1.0, 0.0, -3.0, 3.0]]), "n_steps": 5},
     state0=(1, 6), n_steps=[0, -1, 2.5, "3", NAN])
spec("BallTrajectories", tm.BallTrajectories,
     {"t": torch.linspace(0, 1, 5), "pos": torch.rand(2, 5, 3)},
     t=[torch.tensor([0.0, 0.1, NAN, 0.3, 0.4]), torch.tensor([0.0, 0.2, 0.1, 0.3, 0.4]),
        torch.linspace(0, 1, 4), "t"],
     pos=(2, 5, 3), mask=[torch.ones(2, 4, dtype=torch.bool), "mask"],
     vel=(2, 5, 3))
spec("BallTrajectories(empty)", tm.BallTrajectories,
     {"t": torch.linspace(0, 1, 5), "pos": torch.rand(2, 5, 3)},
     pos=[torch.zeros(0, 5, 3), torch.zeros(2, 0, 3)])
spec("BallTrajectories.head", lambda **kw: balls().head(**kw), {"k": 0.3},
     k=[NAN, -0.5, 0.0, 1.5, "k", None, -3, 0])
spec("BallTrajectories.split", lambda **kw: balls().split(**kw), {"fraction": 0.5},
     fraction=[NAN, 0.0, 1.0, -0.1, "half"], generator="gen")
spec("BallTrajectories.throw", lambda **kw: balls().throw(**kw), {"n": 3},
     n="int1", generator="gen")
spec("BallRegression", tm.BallRegression, {},
     degrees=[(1, 1), (1, -1, 2), (1.5, 1, 2), "abc"], ridge="nonneg",
     batch_shape=[(-1,), "b", (2.5,)])
_T = torch.linspace(0, 0.3, 10).expand(2, 10)
_P = torch.rand(2, 10, 3)
spec("BallRegression.fit", lambda **kw: tm.BallRegression().fit(**kw), {"t": _T, "pos": _P},
     t=[torch.full((2, 10), NAN), torch.rand(2, 9), "t", torch.zeros(2, 10)],
     pos=(2, 10, 3),
     mask=[torch.zeros(2, 10, dtype=torch.bool), torch.ones(2, 9, dtype=torch.bool),
           torch.tensor([[True] * 2 + [False] * 8] * 2)])
spec("BallRegression.predict",
     lambda **kw: tm.BallRegression().fit(_T, _P).predict(**kw),
     {"t_query": torch.linspace(0, 1, 5)},
     t_query=[torch.tensor([0.0, NAN]), torch.tensor([INF]), "t"])
spec("BallRegression.predict(unfitted)", lambda **kw: tm.BallRegression().predict(**kw),
     {"t_query": torch.linspace(0, 1, 5)}, t_query=[])
CASES.pop()  # the unfitted regression's "valid" call is itself the bad input:
CASES.append(("BallRegression.predict[unfitted]",
              lambda: tm.BallRegression().predict(torch.linspace(0, 1, 5)), "fit"))
_CP = {"t": torch.linspace(0, 1.5, 20), "pos": torch.stack(
    [torch.zeros(20), torch.linspace(3, -1, 20), torch.ones(20)], -1)[None]}
spec("catch_point", tm.catch_point, _CP,
     t=[torch.tensor([NAN] * 20), torch.linspace(0, 1, 19), "t", torch.linspace(1.5, 0, 20)],
     pos=(1, 20, 3), base=[[NAN, 0, 0], [0, 0], "b"], normal=[[0, 0, 0], [NAN, 1, 0], [1, 0]],
     r_min=[NAN, -1.0, "r"], r_max=[NAN, 0.1, "r", -1.0])
spec("WorldModel", tm.WorldModel, {},
     kind="choice", dt="pos", hidden="int1", n_members="int1", gravity="nonneg",
     drag="nonneg", residual_scale="nonneg", seed=[1.5, "s", None, torch.tensor([1, 2])])
spec("WorldModel.fit", lambda **kw: tm.WorldModel().fit(**kw),
     {"trajectories": tm.BallPhysics(duration=0.3).throw(2, generator=gen(3)), "n_iter": 1,
      "n_physics": 1},
     trajectories=[None, "balls", torch.rand(2, 5, 3)], n_iter="int0", lr="pos",
     generator="gen", n_physics="int0")
_OBS = tm.BallPhysics().throw(3, generator=gen(4)).head(0.3)
spec("WorldModel.predict", lambda **kw: world_model().predict(**kw),
     {"t_obs": _OBS.times, "p_obs": _OBS.pos, "t_query": torch.linspace(0, 1, 11),
      "mask": _OBS.mask},
     t_obs=[torch.full(_OBS.times.shape, NAN), "t", torch.rand(3, 2)],
     p_obs=tuple(_OBS.pos.shape),
     t_query=[torch.tensor([0.0, NAN]), torch.tensor([1e6]), torch.linspace(0, 1000, 11), "t",
              torch.tensor([[[0.1]]] * 5)],
     mask=[torch.zeros(_OBS.mask.shape, dtype=torch.bool), torch.ones(3, 2, dtype=torch.bool)])
CASES.append(("WorldModel.predict[unfitted]", lambda: tm.WorldModel().predict(
    _OBS.times, _OBS.pos, torch.linspace(0, 1, 5), mask=_OBS.mask), "fit"))
spec("WorldModel.rollout", lambda **kw: world_model().rollout(**kw),
     {"state0": torch.tensor([[0.0, 3.0, 1.0, 0.0, -3.0, 3.0]]), "n_steps": 5},
     state0=(1, 6), n_steps=[0, -1, 2.5, "5", 10**9], dt=[NAN, -0.1, 0.0, "dt"])
spec("WorldModel.estimate_state", lambda **kw: world_model().estimate_state(**kw),
     {"t_obs": _OBS.times, "p_obs": _OBS.pos, "mask": _OBS.mask},
     p_obs=tuple(_OBS.pos.shape), n_iter="int0",
     mask=[torch.zeros(_OBS.mask.shape, dtype=torch.bool)])
spec("WorldModel.catch_bound", lambda **kw: world_model().catch_bound(**kw),
     {"state": torch.tensor([[0.0, 3.0, 1.0, 0.0, -4.0, 3.0]]), "t_obs": torch.linspace(0, 0.2, 5),
      "noise_std": 0.002},
     state=(1, 6), t_obs=[torch.tensor([0.0, NAN]), torch.zeros(2, 5), "t"], noise_std="pos",
     horizon=[NAN, -1.0, 0.0, "2", 1e4],
     normal=[(0.0, 0.0, 0.0), "y", (1.0, 2.0)])
spec("Imagination", tm.Imagination, {"world_model": world_model(), "captured": balls()},
     world_model=[None, "graybox", 3], captured=["balls", torch.rand(3, 5, 3)],
     n_components=[0, -1, 2.5, "k"], widen="nonneg", duration="pos", dt="pos",
     reg="nonneg", noise_std="nonneg")
spec("Imagination(empty capture)", tm.Imagination,
     {"world_model": world_model(), "captured": balls()},
     captured=[tm.BallTrajectories(torch.linspace(0, 1, 5), torch.rand(1, 5, 3),
                                   torch.zeros(1, 5, dtype=torch.bool))])
spec("Imagination.throw", lambda **kw: tm.Imagination(world_model(), balls()).throw(**kw),
     {"n": 3}, n="int1", generator="gen")
CASES.append(("Imagination.throw[before capture]",
              lambda: tm.Imagination(world_model()).throw(3), "capture"))
spec("load_throws", tm.load_throws, {"path": tm.world.io.jugglebot_path()},
     path=[3, None, "/nonexistent/throws.csv"], units=["furlongs", 3],
     max_gap=[-1, 2.5, "3"], min_duration="nonneg", gravity="pos", accel_tol="pos",
     window="pos", fit_tol="pos")
spec("jugglebot_throws", tm.jugglebot_throws, {}, dtype=["float64", 3])
spec("regression_curves", tm.regression_curves,
     {"throws": cached("real", tm.jugglebot_throws), "ks": [3, 5]},
     throws=[None, "real", torch.rand(2, 5, 3)], ks=[[0], [-3], [2.5], "k", [10**6]],
     noise_std="nonneg", degrees=[(1, 1), (1, -1, 2), "abc"], generator="gen")
spec("concat_throws", tm.concat_throws, {"batches": [balls(), balls()]},
     batches=[[], None, [balls(), "x"], "abc"])

# ----------------------------------------------------------------------------- torchmi.dmp
spec("DMP", tm.DMP, {"n_dims": 2, "n_basis": 10},
     n_dims="int1", n_basis="int1", alpha_z="pos", beta_z="pos", alpha_x="pos",
     phase="choice", formulation="choice", batch_shape=[(-1,), (2.5,), "ab", 3],
     overlap="prob")
_DEMO = minimum_jerk_demo(T=200)[1]
spec("DMP.imitate", lambda **kw: tm.DMP(2, 10).imitate(**kw), {"demo": _DEMO, "dt": 0.005},
     demo=[*tensor_bad((200, 2)), torch.rand(0, 2), torch.rand(2, 2)], dt="pos",
     method="choice", regularization="nonneg", n_iter="int1", lr="pos", rest="nonneg",
     yd=(200, 2), ydd=(200, 2))
spec("DMP.rollout", lambda **kw: dmp().rollout(**kw), {},
     y0=tensor_bad((2,)), yd0=tensor_bad((2,)), goal=tensor_bad((2,)),
     tau=[NAN, 0.0, -1.0, "t", torch.tensor([1.0, NAN])], n_steps=[0, -1, 2.5, "5"],
     dt=[NAN, 0.0, -0.1, "dt"])
spec("RhythmicDMP", tm.RhythmicDMP, {"n_dims": 2, "n_basis": 10},
     n_dims="int1", n_basis="int1", alpha_z="pos", beta_z="pos", overlap="prob")
spec("RhythmicDMP.imitate", lambda **kw: tm.RhythmicDMP(2, 10).imitate(**kw),
     {"demo": torch.stack([torch.sin(torch.linspace(0, 6.28, 100)),
                           torch.cos(torch.linspace(0, 6.28, 100))], -1), "dt": 0.01},
     demo=tensor_bad((100, 2)), dt="pos", method="choice")
spec("GaussianBasis", tm.GaussianBasis, {"n_basis": 5, "phase": tm.ExponentialPhase()},
     n_basis="int1", phase=[None, "exp", 3], overlap="prob")
spec("VonMisesBasis", tm.VonMisesBasis, {"n_basis": 5}, n_basis="int1", overlap="prob")
spec("ExponentialPhase", tm.ExponentialPhase, {}, alpha_x="pos")
spec("SchaalPhase", tm.SchaalPhase, {}, alpha_x="pos")
spec("similarity", tm.similarity, {"u": torch.tensor([1.0, 0.0]), "v": torch.tensor([0.0, 2.0])},
     u=tensor_bad((2,)), v=tensor_bad((2,)), eps="pos")

# ----------------------------------------------------------------------------- torchmi.moe
spec("MixtureOfExperts", tm.MixtureOfExperts, {"in_dim": 1, "out_dim": 1, "n_experts": 3},
     in_dim="int1", out_dim="int1", n_experts="int1", gate="choice", gate_covariance="choice",
     expert_covariance="choice", degree="int1", fixed_variance="pos")
_X, _TT, _C = sine_data(60, generator=gen(1))
spec("MixtureOfExperts.fit_em", lambda **kw: moe().fit_em(**kw),
     {"x": _X, "t": _TT, "n_iter": 3},
     x=[*tensor_bad((60, 1)), torch.rand(0, 1), torch.rand(59, 1)],
     t=[*tensor_bad((60, 1)), torch.rand(59, 1)], n_iter="int1", tol="nonneg",
     init=["bogus", 3], generator="gen", reg_covar="nonneg", fixed_variance="pos",
     newton_steps="int0", t_true=(60, 1))
spec("MixtureOfExperts.fit_gradient", lambda **kw: moe().fit_gradient(**kw),
     {"x": _X, "t": _TT, "n_iter": 2, "init": "kmeans", "generator": gen(0)},
     x=tensor_bad((60, 1)), t=tensor_bad((60, 1)), n_iter="int1", lr="pos",
     optimizer="choice", objective=["bogus", 3], init=["bogus", 3], generator="gen")
spec("MixtureOfExperts.fit_em(2 samples)", lambda **kw: moe(n_experts=1).fit_em(**kw),
     {"x": _X, "t": _TT, "n_iter": 2}, x=[torch.rand(1, 1)])
spec("MixtureOfExperts.predict", lambda **kw: moe().predict(**kw), {"x": _X},
     x=tensor_bad((60, 1)))
spec("MixtureOfExperts.log_prob", lambda **kw: moe().log_prob(**kw), {"x": _X, "t": _TT},
     x=tensor_bad((60, 1)), t=tensor_bad((60, 1)))
spec("MixtureOfExperts.sample", lambda **kw: moe().sample(**kw), {"x": _X},
     x=tensor_bad((60, 1)), generator="gen")
spec("MixtureOfExperts.initialize", lambda **kw: moe().initialize(**kw),
     {"x": _X, "t": _TT}, x=tensor_bad((60, 1)), method="choice", generator="gen")
spec("MixtureOfExperts.em_step", lambda **kw: moe().em_step(**kw), {"x": _X, "t": _TT},
     x=tensor_bad((60, 1)), reg_covar="nonneg", newton_steps="int0")

# ----------------------------------------------------------------------------- torchmi.robot
spec("PlanarArm", tm.PlanarArm, {},
     link_lengths=[[NAN, 1.0], [-1.0, 1.0], [0.0, 1.0], [], "ab", [[1.0, 1.0]], torch.tensor(1.0)],
     joint_limits=[[[0, 1]], [[1, 0], [0, 1]], [[NAN, 1], [0, 1]], "lim"],
     base=[[NAN, 0.0], [0.0], "b", [0, 0, 0]])
_Q = torch.rand(4, 2)
spec("PlanarArm.fk", lambda **kw: arm().fk(**kw), {"q": _Q}, q=tensor_bad((4, 2)))
spec("PlanarArm.jacobian", lambda **kw: arm().jacobian(**kw), {"q": _Q}, q=tensor_bad((4, 2)))
spec("PlanarArm.joint_positions", lambda **kw: arm().joint_positions(**kw), {"q": _Q},
     q=tensor_bad((4, 2)))
spec("PlanarArm.ik", lambda **kw: arm().ik(**kw), {"p": torch.tensor([[1.2, 0.5]])},
     p=tensor_bad((1, 2)), elbow="choice", q0=tensor_bad((1, 2)), n_iter="int1",
     damping="nonneg", tol="pos")
spec("PlanarArm.ik(3 links)", lambda **kw: tm.PlanarArm((0.8, 0.6, 0.4)).ik(**kw),
     {"p": torch.tensor([[1.2, 0.5]])}, n_iter="int1", damping=[NAN, -1.0, "d"], tol="pos")
spec("PlanarArm.follow", lambda **kw: arm().follow(**kw),
     {"traj": torch.stack([torch.linspace(1.6, 0.6, 10), torch.linspace(0.2, 1.0, 10)], -1)},
     traj=tensor_bad((10, 2)), elbow="choice")
spec("PlanarArm.reachable", lambda **kw: arm().reachable(**kw), {"p": torch.rand(3, 2)},
     p=tensor_bad((3, 2)), elbow=["bogus", 3])
spec("Circle", tm.Circle, {"center": [[1.4, 0.0]], "radius": [0.1]},
     center=[[[NAN, 0.0]], [[1.0]], "c"],
     radius=[[NAN], [-0.1], [0.0], "r", [[0.1]]])
spec("Circle(K mismatch)", tm.Circle, {"center": [[1.0, 0.0], [2.0, 0.0]], "radius": [0.1, 0.2]},
     radius=[[0.1, 0.2, 0.3]])
spec("Box", tm.Box, {"low": [0.2, 0.8], "high": [0.6, 1.0]},
     low=[[NAN, 0.8], [0.2], "l"],
     high=[[INF, 1.0], [0.1, 1.0], [0.6], "h"])
spec("Box(K mismatch)", tm.Box, {"low": [[0.0, 0.0], [1.0, 1.0]], "high": [[0.5, 0.5], [2, 2]]},
     high=[[[0.5, 0.5], [2, 2], [3, 3]]])
_SCENE = [tm.Circle([[1.4, 0.0]], [0.1])]
_QT = torch.rand(3, 5, 2)
for _name, _fn in [("collides", tm.collides), ("clearance", tm.clearance),
                   ("collision_penalty", tm.collision_penalty)]:
    spec(_name, lambda _fn=_fn, **kw: _fn(**kw),
         {"arm": arm(), "q_traj": _QT, "obstacles": _SCENE},
         arm=[None, "arm", 3], q_traj=tensor_bad((3, 5, 2)),
         obstacles=[None, "circle", [3], [_SCENE[0], "x"]],
         # a number >= 0 or one radius per link (2 links): a 2-vector is valid, a 3-vector not
         link_radius=[v for v in KINDS["nonneg"]() if not (torch.is_tensor(v) and v.numel() == 2)]
         + [torch.tensor([0.1, 0.1, 0.1]), torch.tensor([0.1, -0.1])])
spec("collision_penalty(margin)", tm.collision_penalty,
     {"arm": arm(), "q_traj": _QT, "obstacles": _SCENE}, margin="nonneg")
spec("path_length", tm.path_length, {"y": torch.rand(3, 5, 2)},
     y=[*tensor_bad((3, 5, 2))[:4], torch.tensor(1.0)])
_URDF = tm.default_arm().urdf()
spec("SerialArm", tm.SerialArm, {"urdf": _URDF, "end_link": "end_effector"},
     urdf=["not xml", "<robot", "<html></html>", "<robot name='r'></robot>", 3, None],
     end_link=["nope", 3, None])
spec("SerialArm.from_urdf", tm.SerialArm.from_urdf,
     {"urdf_or_path": _URDF, "end_link": "end_effector"},
     urdf_or_path=["/nonexistent.urdf", 3, None, "<robot"], end_link=["nope", 3])
spec("SerialArm.fk", lambda **kw: tm.SerialArm(_URDF, "end_effector").fk(**kw),
     {"q": torch.rand(3, 2)}, q=tensor_bad((3, 2)))

# ----------------------------------------------------------------------------- torchmi.momp / tasks
_D3 = cached("d3", lambda: tm.DMP(2, 5, batch_shape=(3,)))
spec("MoMP", tm.MoMP, {"primitives": _D3, "stimuli": torch.rand(3, 2), "bandwidth": 0.4},
     primitives=[None, "dmp", tm.DMP(2, 5), 3],
     stimuli=[*tensor_bad((3, 2))[:4], torch.rand(4, 2)],
     bandwidth=[NAN, 0.0, -1.0, "b", [0.1, 0.2, 0.3]], kappa="pos", xi="nonneg",
     weight_std="nonneg", offset_std="nonneg", min_std_fraction="prob", memory="int1",
     n_best="int1", gate_model=["moe", 3])
_STIM = torch.tensor([[1.0, 0.5]])
spec("MoMP.gate", lambda **kw: momp().gate(**kw), {"x": _STIM}, x=tensor_bad((1, 2)))
spec("MoMP.plan", lambda **kw: momp().plan(**kw),
     {"x": _STIM, "y0": torch.tensor([[1.2, 0.3]]), "goal": _STIM, "tau": torch.tensor([0.8])},
     x=tensor_bad((1, 2)), y0=tensor_bad((1, 2)), goal=tensor_bad((1, 2)),
     tau=[torch.tensor([NAN]), torch.tensor([0.0]), torch.tensor([-1.0]), "t"],
     n_steps=[0, -1, 2.5], dt=[NAN, 0.0, -0.1])
spec("MoMP.explore", lambda **kw: momp().explore(**kw), {"x": _STIM},
     x=tensor_bad((1, 2)), generator="gen")
spec("MoMP.update", lambda **kw: momp().update(**kw),
     {"x": _STIM, "eps": torch.zeros(1, momp().theta().shape[-1]), "rewards": torch.tensor([0.5])},
     x=tensor_bad((1, 2)), eps=[torch.full((1, momp().theta().shape[-1]), NAN), torch.zeros(1, 3),
                                "eps"],
     rewards=[torch.tensor([NAN]), torch.tensor([0.5, 0.5]), "r", torch.tensor([-INF])],
     weight=[NAN, -1.0, "w"])
spec("catching_momp", tm.catching_momp, {},
     rest=[[NAN, 0.3], [1.2], "r"], n_basis="int1", bandwidth="pos", weight_std="nonneg",
     offset_std="nonneg", stimuli=[torch.full((3, 2), NAN), torch.rand(3, 3), "s"])
spec("PoWERMemory", tm.PoWERMemory, {"n_policies": 3, "n_params": 4},
     n_policies="int1", n_params="int1", memory="int1", n_best="int1")
spec("CatchingTask", lambda **kw: tm.CatchingTask(**kw),
     {"arm": tm.default_arm(), "world": tm.BallPhysics()},
     arm=[None, "arm", 3], world=[None, "physics", 3],
     obstacles=[["c"], 3, [tm.Circle([[1.0, 1.0]], [0.1]), None]],
     observe_time=[NAN, 0.0, -0.1, "t", 5.0, 0.015], predictor=["bogus", 3],
     rest=[[NAN, 0.3], [1.2], "r", [5.0, 5.0]], reward_sigma="pos", success_threshold="prob",
     control_dt="pos", phase_step="pos", plan_span="pos", min_duration="pos",
     goal_variations="int0", variation_radius="nonneg", link_radius="nonneg", elbow="choice")
spec("CatchingTask.run", lambda **kw: task().run(**kw), {"policy": momp(), "n": 4},
     policy=[None, tm.DMP(2, 5), "momp"], n="int1", generator="gen", balls=["b", 3])


class _ShortWorld:
    """A world whose throw(n) returns fewer throws than asked."""

    def throw(self, n, generator=None):
        return tm.BallPhysics().throw(max(n - 1, 1), generator=generator)


spec("CatchingTask.run(short world)", lambda **kw: tm.CatchingTask(**kw).run(momp(), 4),
     {"arm": tm.default_arm(), "world": tm.BallPhysics()}, world=[_ShortWorld()])
spec("CatchingTask.practice", lambda **kw: task().practice(**kw),
     {"policy": momp(), "n_trials": 4, "batch_size": 2},
     policy=[None, tm.DMP(2, 5)], n_trials="int1", batch_size="int1", generator="gen",
     weight=[NAN, -1.0, "w"])

# ----------------------------------------------------------------------------- training and io
spec("MentalTraining", lambda **kw: tm.MentalTraining(**kw),
     {"task": tm.CatchingTask(tm.default_arm(), tm.BallPhysics()), "momp": momp()},
     task=[None, "task", 3], momp=[None, tm.DMP(2, 5), "momp"], world_model=["bogus", 3],
     eta="int1", chi="int0", cycles="int1", imagined_reward_weight="nonneg", batch_size="int1",
     n_eval="int1", eval_seed=[1.5, "s", None], divergence_threshold="pos", fit_iter="int0",
     widen="nonneg", imagined_noise=[NAN, -1.0, "n"])
spec("MentalTraining.run",
     lambda **kw: tm.MentalTraining(tm.CatchingTask(tm.default_arm(), tm.BallPhysics()),
                                    momp(), eta=2, chi=0, cycles=1, n_eval=4).run(**kw),
     {"seed": 0}, seed=[1.5, "s", None], generator="gen")
spec("save", tm.save, {"module": moe(), "path": "/tmp/torchmi_fuzz_valid.ckpt"},
     module=[None, "moe", torch.nn.Linear(2, 2)], path=[3, None])
spec("load", tm.load, {"path": "moe_sine"},
     path=[3, None, "/nonexistent/file.ckpt", __file__])


# ----------------------------------------------------------------------------- more methods
spec("MoMP.rollouts", lambda **kw: momp().rollouts(**kw),
     {"y0": torch.tensor([[1.2, 0.3]]), "goal": _STIM, "tau": torch.tensor([0.8])},
     y0=tensor_bad((1, 2)), goal=tensor_bad((1, 2)),
     tau=[torch.tensor([NAN]), torch.tensor([0.0]), "t"], n_steps=[0, -1, 2.5])
spec("MoMP.update_responsibilities", lambda **kw: momp().update_responsibilities(**kw),
     {"x": _STIM, "rewards": torch.tensor([0.5])},
     x=tensor_bad((1, 2)), rewards=[torch.tensor([NAN]), "r", torch.tensor([0.5, 0.5])],
     weight=[NAN, -1.0, "w"])
spec("MoMP.fit_gate", lambda **kw: momp().fit_gate(**kw),
     {"x": torch.rand(40, 2) + 0.5, "t": torch.rand(40, 2) * 0.01, "n_iter": 2},
     x=tensor_bad((40, 2)), t=tensor_bad((40, 2))[:4], n_iter="int1",
     gate_covariance="choice", reg_covar="nonneg", tol="nonneg")
spec("MoMP.set_theta", lambda **kw: momp().set_theta(**kw),
     {"theta": momp().theta()}, theta=[torch.full_like(momp().theta(), NAN), torch.zeros(3),
                                       "theta"])
spec("PoWERMemory.add", lambda **kw: tm.PoWERMemory(3, 4).add(**kw),
     {"theta": torch.zeros(2, 3, 4), "share": torch.full((2, 3), 1 / 3),
      "reward": torch.tensor([0.5, 0.2])},
     theta=[torch.full((2, 3, 4), NAN), torch.zeros(2, 3, 5), "th"],
     share=[torch.full((2, 3), NAN), torch.zeros(2, 4)],
     reward=[torch.tensor([NAN, 0.0]), torch.tensor([0.5]), "r"])
spec("BallRegression.velocity", lambda **kw: tm.BallRegression().fit(_T, _P).velocity(**kw),
     {"t_query": torch.linspace(0, 1, 5)}, t_query=[torch.tensor([0.0, NAN]), "t"])
spec("WorldModel.spread", lambda **kw: world_model().spread(**kw),
     {"state0": torch.tensor([[0.0, 3.0, 1.0, 0.0, -3.0, 3.0]]), "n_steps": 5},
     state0=tensor_bad((1, 6))[:4], n_steps=[0, -1, 2.5, "5"])
spec("WorldModel.acceleration", lambda **kw: world_model().acceleration(**kw),
     {"p": torch.rand(4, 3), "v": torch.rand(4, 3)}, p=tensor_bad((4, 3)), v=tensor_bad((4, 3)))
spec("Imagination.capture", lambda **kw: tm.Imagination(world_model()).capture(**kw),
     {"captured": balls()}, captured=[None, "b", torch.rand(3, 5, 3)], n_iter="int1")
spec("Imagination.sample_release",
     lambda **kw: tm.Imagination(world_model(), balls()).sample_release(**kw), {"n": 3},
     n="int1", generator="gen")
spec("BallTrajectories.to_csv", lambda **kw: balls().to_csv(**kw),
     {"path": "/tmp/torchmi_fuzz_throws.csv"}, path=[3, None])
spec("RhythmicDMP.rollout",
     lambda **kw: tm.RhythmicDMP(2, 10).imitate(
         torch.stack([torch.sin(torch.linspace(0, 6.28, 100)),
                      torch.cos(torch.linspace(0, 6.28, 100))], -1), dt=0.01).rollout(**kw),
     {}, y0=tensor_bad((2,))[:4], goal=tensor_bad((2,))[:4],
     tau=[NAN, 0.0, -1.0, "t"], amplitude=[NAN, -1.0, "a"], n_steps=[0, -1, 2.5],
     dt=[NAN, 0.0, "dt"])
spec("Circle.sdf", lambda **kw: tm.Circle([[1.0, 0.0]], [0.1]).sdf(**kw),
     {"p": torch.rand(4, 2)}, p=tensor_bad((4, 2)))
spec("Box.segment_distance", lambda **kw: tm.Box([0, 0], [1, 1]).segment_distance(**kw),
     {"a": torch.rand(4, 2), "b": torch.rand(4, 2)}, a=tensor_bad((4, 2)), b=tensor_bad((4, 2)))
spec("Circle.segment_hits", lambda **kw: tm.Circle([[1.0, 0.0]], [0.1]).segment_hits(**kw),
     {"a": torch.rand(4, 2), "b": torch.rand(4, 2)}, a=tensor_bad((4, 2))[:4],
     radius="nonneg")
spec("CatchingTask.predict_catch", lambda **kw: task().predict_catch(**kw), {"balls": balls()},
     balls=[None, "b", torch.rand(2, 5, 3)])
spec("MentalTraining.run(world model kind)", lambda **kw: tm.MentalTraining(**kw),
     {"task": tm.CatchingTask(tm.default_arm(), tm.BallPhysics()), "momp": momp(),
      "world_model": "graybox"}, world_model=["bayesian"], imagined_world=[3, "world"])


# ----------------------------------------------------------------------------- wrong units
spec("BallPhysics(units)", tm.BallPhysics, {}, dt=[10.0, 1.0], duration=[1500.0])
spec("WorldModel(units)", tm.WorldModel, {}, dt=[50.0])
spec("Imagination(units)", tm.Imagination, {"world_model": world_model()},
     duration=[1000.0], dt=[10.0])
spec("CatchingTask(units)", tm.CatchingTask, {"arm": tm.default_arm(), "world": tm.BallPhysics()},
     reward_sigma=[5.0], variation_radius=[3.0], control_dt=[10.0], observe_time=[250.0])


spec("AimedRelease", tm.AimedRelease, {},
     x_range=[(NAN, 0.5), (1.0, 0.0), (0.0,), "ab", None], time_range=[(0.0, 1.0), (-1.0, 1.0)],
     radius_range=[(-1.0, 1.0)], angle_range_deg=[(INF, 10.0)])
spec("regression_curves(captured)", tm.regression_curves,
     {"throws": cached("real", tm.jugglebot_throws), "ks": [3, 5]}, captured=["c", 3])


# ----------------------------------------------------------------------------- the checks
@contextmanager
def time_limit(seconds: int):
    def handler(signum, frame):
        raise TimeoutError(f"call did not return within {seconds} s (a hang)")
    old = signal.signal(signal.SIGALRM, handler)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


VALID = [(label, fn) for label, fn, arg in CASES if not arg]
BAD = [(label, fn, arg) for label, fn, arg in CASES if arg]


@pytest.mark.parametrize("label,fn", VALID, ids=[c[0] for c in VALID])
def test_valid_call_succeeds(label, fn):
    """The base call of every case works, so each bad case differs from it in one argument."""
    with time_limit(60):
        fn()


@pytest.mark.parametrize("label,fn,arg", BAD, ids=[c[0] for c in BAD])
def test_bad_argument_gets_a_clear_error(label, fn, arg):
    with time_limit(20):
        try:
            out = fn()
        except (TypeError, ValueError, FileNotFoundError) as exc:
            msg = str(exc)
            assert arg in msg, f"{label}: the error does not name {arg!r}: {type(exc).__name__}: " \
                               f"{msg}"
            return
        except Exception as exc:  # noqa: BLE001 - anything else is the defect under test
            pytest.fail(f"{label}: raised {type(exc).__name__} (not a TypeError/ValueError): "
                        f"{exc}")
    pytest.fail(f"{label}: accepted the bad value of {arg!r} and returned {_short(out)}")


# ----------------------------------------------------------------------------- accepted look-alikes
def test_zero_dim_tensors_and_numpy_numbers_count_as_numbers():
    """A 0-d tensor where a float is expected and a numpy integer where an int is expected are
    the same number (documented in the README's conventions)."""
    a = tm.BallPhysics(gravity=torch.tensor(9.81), drag=np.float64(0.02)).throw(
        np.int64(3), generator=gen(0))
    b = tm.BallPhysics(gravity=9.81, drag=0.02).throw(3, generator=gen(0))
    assert torch.equal(a.pos, b.pos)
    m = tm.MixtureOfExperts(np.int64(1), 1, torch.tensor(3))
    assert m.n_experts == 3 and isinstance(m.n_experts, int)
    assert math.isclose(tm.DMP(2, 5, alpha_z=torch.tensor(20.0)).alpha_z, 20.0)
