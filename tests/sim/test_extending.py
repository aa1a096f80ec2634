"""docs/extending.md's "adding a channel" example is real code that works.

The page's first Python block (a channel class and the registry line) is executed in the namespace of
``cnet_env.sim.channels``; the registry and the list of channel names are then patched the way the edit would change
them, and the new channel runs through PettingZoo's API test and a seeded episode. So the page cannot drift from
the interface it documents.

Its "from a file of one's own" example, ``docs/examples/p_persistent_csma.py``, is executed as a user would
(``runpy``) and checked against the package's ``csma``.
"""

from __future__ import annotations

import re
import runpy
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import cnet_env
from cnet_env.evaluation import continuous
from cnet_env.sim import channels, config
from cnet_env.sim.config import ConsensusConfig

PAGE = Path(__file__).resolve().parents[2] / "docs" / "extending.md"


def example_channel() -> type:
    block = re.search(r"```python\n(.*?)```", PAGE.read_text(), re.S)
    assert block is not None, "docs/extending.md lost its example"
    namespace = dict(vars(channels))
    namespace["registry"] = SimpleNamespace(CHANNELS={})  # the block fills a fresh registry, not the package's
    exec(compile(block.group(1), str(PAGE), "exec"), namespace)  # noqa: S102 (our own documentation)
    registry = namespace["CHANNELS"]
    assert list(registry)[: len(channels.CHANNELS)] == list(channels.CHANNELS)  # the old ones, in order
    (new,) = [cls for name, cls in registry.items() if name not in channels.CHANNELS]
    return new


def test_the_documented_channel_plugs_in(monkeypatch: pytest.MonkeyPatch) -> None:
    from pettingzoo.test import parallel_api_test

    cls = example_channel()
    monkeypatch.setitem(channels.CHANNELS, cls.name, cls)
    monkeypatch.setattr(config, "MAC_NAMES", tuple(channels.CHANNELS))
    env = cnet_env.parallel_env(mac=cls.name, n_agents=3, tau=0.03, dt=0.01, max_cycles=300)
    parallel_api_test(env, num_cycles=300)
    env = cnet_env.parallel_env(mac=cls.name, n_agents=3, tau=0.03, dt=0.01, max_cycles=300)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    totals = dict.fromkeys(("attempts", "starts", "refusals"), 0)
    while env.agents:
        _, _, _, _, infos = env.step({a: int(rng.random() < 0.3) for a in env.agents})
        for key in totals:
            totals[key] += infos["agent_0"][key]
    # half the requests are dropped, as the example's admit() says
    assert totals["starts"] + totals["refusals"] == totals["attempts"] > 100
    assert 0.35 < totals["starts"] / totals["attempts"] < 0.65


# ------------------------------------------------------------------------------------------- a channel from outside
EXAMPLE = PAGE.parent / "examples" / "p_persistent_csma.py"


@pytest.fixture
def registry() -> Iterator[None]:
    """Whatever a test registers is gone afterwards (the registry is per process, shared by every test)."""
    before = dict(channels.CHANNELS)
    yield
    channels.CHANNELS.clear()
    channels.CHANNELS.update(before)


def _run(mac: str, backoff: float | None = None, p_request: float = 0.08, steps: int = 1500,
         seed: int = 3, **mac_params: float) -> dict[str, np.ndarray]:
    """One seeded batched run with a fixed request stream: every step's discrete outcomes, stacked."""
    from cnet_env.sim.core import ConsensusCore

    config = ConsensusConfig(n_agents=5, mac=mac, tau=0.04, dt=0.01, backoff=backoff, mac_params=mac_params or None)
    core = ConsensusCore(config, n_copies=32)
    obs = [core.reset(seed=seed)]
    requests = np.random.default_rng(11)
    keys = ("cost", "starts", "deferrals", "losses", "collisions", "deliveries", "started", "delivered")
    out: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    for _ in range(steps):
        result = core.step(requests.random((32, 5)) < p_request)
        for key in keys:
            out[key].append(np.asarray(getattr(result, key)).copy())
        obs.append(core.observe())
    stacked = {key: np.stack(values) for key, values in out.items()}
    stacked["obs"] = np.stack(obs)
    return stacked


def test_the_p_persistent_csma_example_runs_from_its_own_file(registry: None) -> None:
    """docs/examples/p_persistent_csma.py, executed as a user's file: registered from outside, it works in
    ConsensusConfig, PettingZoo's API test and evaluate; with p = 1 it is the package's csma with a one-step
    backoff, step for step at the same seed; with p < 1 requests sensed idle are deferred, and fewer packets collide."""
    from pettingzoo.test import parallel_api_test

    from cnet_env.evaluation import evaluate
    from cnet_env.policies import EventTriggered

    excerpt = re.search(r"```python\n# docs/examples/p_persistent_csma\.py \(excerpt\)\n(.*?)```", PAGE.read_text(),
                        re.S)
    assert excerpt is not None, "docs/extending.md lost the example's excerpt"
    assert excerpt.group(1) in EXAMPLE.read_text(), "the excerpt in docs/extending.md is not the file's own text"
    namespace = runpy.run_path(str(EXAMPLE))
    assert channels.channel_class("p_csma") is namespace["PPersistentCsmaChannel"]
    assert ConsensusConfig(mac="p_csma").params.p == 0.5  # the block's default
    low = ConsensusConfig(mac="p_csma", mac_params={"p": 0.25})
    assert low.channel is namespace["PPersistentCsmaChannel"] and low.params.p == 0.25
    assert low != ConsensusConfig(mac="p_csma") and low == ConsensusConfig(mac="p_csma", mac_params={"p": 0.25})
    assert "p_csma" not in config.MAC_NAMES  # the package's own names are unchanged

    # p = 1: the package's csma with backoff = dt (a deferred request senses again at the next step)
    persistent, csma = _run("p_csma", p=1.0), _run("csma", backoff=0.01)
    assert persistent["deferrals"].sum() > 100 and persistent["collisions"].sum() > 10
    for key, values in csma.items():
        np.testing.assert_array_equal(persistent[key], values, err_msg=key)
    # ... and not the package's csma with its default window (a random backoff of 1…4 steps)
    assert not np.array_equal(persistent["started"], _run("csma")["started"])

    # p < 1: a request sensed idle waits with probability 1 − p, so more deferrals, fewer starts, fewer collisions
    spread = _run("p_csma", p=0.25)
    assert spread["deferrals"].sum() > 2 * persistent["deferrals"].sum()
    assert spread["starts"].sum() < persistent["starts"].sum()
    collided = {name: run["collisions"].sum() / run["starts"].sum() for name, run in (("1", persistent),
                                                                                        ("low", spread))}
    assert collided["low"] < 0.75 * collided["1"], collided

    # the faces: PettingZoo's API test, and the one evaluation of every policy
    small = {"n_agents": 3, "mac": "p_csma", "mac_params": {"p": 0.25}, "tau": 0.03, "dt": 0.01}
    parallel_api_test(cnet_env.parallel_env(max_cycles=200, **small), num_cycles=200)
    result = evaluate(EventTriggered(0.2), ConsensusConfig(**small), grid=True, n_copies=16, max_steps=3000,
                      target_rel_stderr=0.5, seed=0)
    assert result.normalized_cost > 0 and result.load > 0 and result.collision_rate >= 0
    assert not continuous.supports(EventTriggered(0.2), ConsensusConfig(**small))
    # the block checks its parameter; the configuration refuses a name the block does not have
    for bad in (0.0, 1.5, True):
        with pytest.raises(ValueError, match=r"p must be a persistence probability in \(0, 1\]"):
            ConsensusConfig(mac="p_csma", mac_params={"p": bad})
    with pytest.raises(ValueError, match=r"mac_params holds \['q'\], which mac='p_csma' does not take"):
        ConsensusConfig(mac="p_csma", mac_params={"q": 0.5})
    with pytest.raises(ValueError, match=r"mac_params holds \['backoff'\]"):  # a keyword of the configuration
        ConsensusConfig(mac="p_csma", mac_params={"backoff": 0.02})
    with pytest.raises(TypeError, match="mac_params must be a mapping"):
        ConsensusConfig(mac="p_csma", mac_params=[("p", 0.5)])  # type: ignore[arg-type]


def test_register_channel_checks_what_it_is_given(registry: None) -> None:
    class Nameless(channels.CsmaChannel):  # inherits "csma"
        pass

    class Mine(channels.AlohaChannel):
        name = "mine"

    class Other(channels.AlohaChannel):
        name = "mine"

    with pytest.raises(TypeError, match="cls must be a subclass of cnet_env.sim.channels.Channel"):
        channels.register_channel(dict)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="cls.name must be a non-empty string.*inherits name='csma'"):
        channels.register_channel(Nameless)
    assert channels.register_channel(Mine) is Mine and channels.register_channel(Mine) is Mine
    with pytest.raises(ValueError, match="cls.name='mine' is already registered.*replace=True"):
        channels.register_channel(Other)
    assert channels.register_channel(Other, replace=True) is Other
    assert ConsensusConfig(mac="mine").mac == "mine"

    class Aloha(channels.AlohaChannel):
        name = "aloha"

    with pytest.raises(ValueError, match="the package's own channel"):
        channels.register_channel(Aloha, replace=True)
    # the event form is not inherited: a subclass of ALOHA is not simulated event by event unless it says so
    assert channels.AlohaChannel.has_event_form() and not Mine.has_event_form()
    with pytest.raises(ValueError, match="mac must be one of"):
        continuous.simulate(continuous.PoissonStarts(1.0), 2, 1.0, "mine", rng=np.random.default_rng(0))
    assert channels.unregister_channel("mine") is Other
    with pytest.raises(ValueError, match="mac must be one of"):
        ConsensusConfig(mac="mine")
    with pytest.raises(ValueError, match="one of the package's own channels"):
        channels.unregister_channel("csma")
    with pytest.raises(ValueError, match="name must be a registered channel"):
        channels.unregister_channel("mine")


# --------------------------------------------------------------- what a plug-in declares and returns is checked
def test_register_channel_refuses_a_declaration_outside_its_values(registry: None) -> None:
    """A misspelt ``reception_loss`` would mean "no interference" without a word (the base class tests for
    ``"interference"`` only): ``register_channel`` refuses it, and every other closed declaration, listing the
    allowed values; the package's own channels pass the same check."""
    from cnet_env.sim.channel_interface import CLOSED_DECLARATIONS, FLAG_DECLARATIONS, check_declarations

    for cls in channels.CHANNELS.values():
        check_declarations(cls)
    for attribute, allowed in CLOSED_DECLARATIONS.items():
        bad = type(f"Bad_{attribute}", (channels.AlohaChannel,),
                   {"name": f"bad_{attribute}", attribute: "interferance"})
        with pytest.raises(ValueError, match=rf"Bad_{attribute}\.{attribute} must be one of "
                                             rf"{re.escape(str(allowed))}, got 'interferance'"):
            channels.register_channel(bad)
        assert bad.name not in channels.CHANNELS
        wrong = type(f"Wrong_{attribute}", (channels.AlohaChannel,), {"name": f"wrong_{attribute}", attribute: 1})
        with pytest.raises(TypeError, match=rf"{attribute} must be a string, one of"):
            channels.register_channel(wrong)
    for flag in FLAG_DECLARATIONS:
        bad = type(f"Flag_{flag}", (channels.AlohaChannel,), {"name": f"flag_{flag}", flag: "yes"})
        with pytest.raises(TypeError, match=rf"Flag_{flag}\.{flag} must be a bool \(True or False\), got str 'yes'"):
            channels.register_channel(bad)


class _Admits(channels.AlohaChannel):
    """A plug-in whose ``admit`` returns whatever the test sets in ``answer`` (a callable of ``want``)."""

    name = "admits_anything"
    answer = staticmethod(lambda want: channels.Admission(want))

    def admit(self, want, step, uniforms):
        return type(self).answer(want)


def _step_with(answer, want_prob: float = 0.3):
    from cnet_env.sim.core import ConsensusCore

    _Admits.answer = staticmethod(answer)
    channels.register_channel(_Admits)
    core = ConsensusCore(ConsensusConfig(n_agents=4, mac=_Admits.name, tau=0.02, dt=0.01), n_copies=3)
    core.reset(seed=0)
    actions = np.random.default_rng(0).random((3, 4)) < want_prob
    actions[0, 1] = False  # agent 1 of copy 0 never asks
    return core.step(actions)


def test_the_core_refuses_a_plugin_that_starts_agents_that_never_asked(registry: None) -> None:
    """Starting everyone, asked or not, used to run on with silently wrong numbers; now the step raises, naming
    the channel class, the step, the copy and the agent. A valid answer runs as before."""
    assert _step_with(lambda want: channels.Admission(want.copy())).starts.sum() >= 0
    with pytest.raises(ValueError, match=r"_Admits\.admit \(mac='admits_anything'\): Admission\.started holds "
                                         r"agent \d of copy 0 at step 0, which did not ask to transmit"):
        _step_with(lambda want: channels.Admission(np.ones_like(want)))
    with pytest.raises(ValueError, match=r"Admission\.refused holds agent"):
        _step_with(lambda want: channels.Admission(np.zeros_like(want), refused=np.ones_like(want)))
    with pytest.raises(ValueError, match=r"is both started and deferred"):
        _step_with(lambda want: channels.Admission(want.copy(), deferred=want.copy()), want_prob=1.0)


def test_the_core_names_a_plugin_whose_admission_has_the_wrong_shape_or_type(registry: None) -> None:
    """A wrong shape or type used to fail deep inside numpy (a broadcast or a ring buffer's copy) without naming
    the channel; now the step says which channel and which field."""
    with pytest.raises(TypeError, match=r"_Admits\.admit \(mac='admits_anything'\) must return a "
                                        r"cnet_env\.sim\.channels\.Admission, got ndarray"):
        _step_with(lambda want: want)
    with pytest.raises(ValueError, match=r"_Admits\.admit .*Admission\.started must have shape \(3, 4\) "
                                         r"\(copies, agents\), got \(4,\)"):
        _step_with(lambda want: channels.Admission(want[0]))
    with pytest.raises(TypeError, match=r"Admission\.started must be a numpy bool array of shape \(3, 4\), got "
                                        r"int64 array"):
        _step_with(lambda want: channels.Admission(want.astype(np.int64)))
    with pytest.raises(TypeError, match=r"Admission\.deferred must be a numpy bool array .* or None, got list"):
        _step_with(lambda want: channels.Admission(want.copy(), deferred=[]))


def test_the_admission_check_allows_requests_that_waited_and_skips_the_package_own() -> None:
    """A start of a request that waited inside the MAC (``pending()`` before the step) is a request: the
    p-persistent example (from outside, so checked) runs; the package's own channels are trusted (no check)."""
    from cnet_env.sim.channel_interface import check_admission
    from cnet_env.sim.core import ConsensusCore

    for mac in channels.BUILTIN_CHANNELS:
        assert not ConsensusCore(ConsensusConfig(mac=mac)).check_admission
    core = ConsensusCore(ConsensusConfig(n_agents=3, mac="slotted_aloha", tau=0.02, dt=0.01), n_copies=2)
    core.reset(seed=0)
    want = np.zeros((2, 3), dtype=bool)
    queued = np.zeros((2, 3), dtype=bool)
    queued[1, 2] = True
    started = queued.copy()
    check_admission(core.channel, channels.Admission(started), want, queued, 2)  # waited: fine
    with pytest.raises(ValueError, match=r"SlottedAlohaChannel\.admit .*agent 2 of copy 1 at step 2"):
        check_admission(core.channel, channels.Admission(started), want, None, 2)
