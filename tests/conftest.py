"""Shared fixtures: small procedural data made by the tests themselves; nothing from ../shared."""
import os

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import pytest
import trimesh

from devices.frame import Intrinsics


@pytest.fixture(scope="session")
def small_intr() -> Intrinsics:
    return Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)


@pytest.fixture(scope="session")
def sim_cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("simcache")
    os.environ["ANY6D_CACHE"] = str(d)
    return d


@pytest.fixture(scope="session")
def short_sequence(tmp_path_factory):
    """A 24-frame synthetic recording (320x240) of a textured procedural blob with an occluder."""
    from tracker.sim.synthetic import SimSpec, generate
    spec = SimSpec(object="shape:blob:3", frames=24, width=320, height=240, fx=300.0, profile="smooth",
                   occluders=1, seed=1)
    return generate(spec, tmp_path_factory.mktemp("seq") / "rec")


def box_mesh(extents=(0.1, 0.08, 0.06)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents)


@pytest.fixture
def slow_realtime_read():
    """Reads a source spec with realtime pacing on a fake clock, as a consumer taking 100 ms a frame
    would; returns (frame indices, the exhausted source)."""
    from devices import open_source

    def read(spec: str):
        clock = {"t": 0.0}
        src = open_source(spec, realtime=True, clock=lambda: clock["t"],
                          sleep=lambda s: clock.__setitem__("t", clock["t"] + s))
        got = []
        for f in src:
            got.append(f.index)
            clock["t"] += 0.1
        return got, src
    return read
