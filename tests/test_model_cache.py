"""The disk cache of the simulated scene's classifier (``app/classifiers/model_cache.py``) and
``delineate serve`` using it.

One real (tiny) training per module; the tests about keys, damage and pruning count
calls to a stand-in trainer that returns that model."""

from __future__ import annotations

import io
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from analysis.models import Model, load, save
from app.classifiers import model_cache, scene_model
from app.classifiers.model_cache import (
    MAX_ENTRIES,
    cache_path,
    cached_scene_model,
    default_cache_dir,
    prune,
    scene_model_key,
)
from app.classifiers.progress import TRAINING_LABEL, training_progress
from hardware.sim.scene import SCENES_DIR

# one real training for the whole module, on one worker
pytestmark = pytest.mark.xdist_group("model_cache")

ROOT = Path(__file__).resolve().parents[1]
SCENE = "concentric"
TINY: dict[str, Any] = {"per_material": 8, "per_edge": 0}
"""About 25 probes on the concentric stack: enough for three classes; a few seconds once
numba's cache holds librosa's compiled feature code (the run's first training compiles
it: a minute more on a loaded 2-core machine)."""


def feature_rows(model: Model, n: int = 12) -> list[dict[str, float]]:
    rng = np.random.default_rng(5)
    return [{name: float(rng.normal()) for name in model.feature_names} for _ in range(n)]


@pytest.fixture(scope="module")
def first_training(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``cached_scene_model`` on an empty cache with the tiny training: the result, its
    folder and every progress call."""
    directory = tmp_path_factory.mktemp("model-cache")
    calls: list[tuple[int, int]] = []
    result = cached_scene_model(
        SCENE, cache_dir=directory, progress=lambda d, t: calls.append((d, t)), **TINY
    )
    return {"result": result, "dir": directory, "progress": calls}


@pytest.fixture
def trainer(monkeypatch: pytest.MonkeyPatch, first_training: dict[str, Any]) -> list[dict]:
    """Replace training by a stand-in that records its arguments and returns the
    module's model; the list of calls."""
    calls: list[dict] = []

    def stand_in(scene: Any, **kwargs: Any) -> Model:
        calls.append({"scene": scene, **kwargs})
        if kwargs.get("progress") is not None:
            kwargs["progress"](0, 1)
            kwargs["progress"](1, 1)
        return first_training["result"].model

    monkeypatch.setattr(scene_model, "train_scene_model", stand_in)
    return calls


def test_the_first_call_trains_with_progress_and_writes_the_cache(first_training):
    result, calls = first_training["result"], first_training["progress"]
    assert not result.from_cache
    assert result.path is not None and result.path.parent == first_training["dir"]
    assert result.path.name.startswith(f"{SCENE}-svm-") and result.path.suffix == ".skops"
    assert load(result.path).classes == ["pla15", "pla5", "tpu"] == result.model.classes
    total = calls[0][1]
    assert total >= 24  # 8 whole contacts of each of the three materials
    assert calls == [(done, total) for done in range(total + 1)]
    assert not [p for p in first_training["dir"].iterdir() if p.name.endswith(".partial")]


def test_a_second_call_reads_the_cache_and_predicts_the_same(first_training, monkeypatch):
    def no_training(*args: Any, **kwargs: Any) -> Model:
        raise AssertionError("trained again although the classifier was cached")

    monkeypatch.setattr(scene_model, "train_scene_model", no_training)
    first = first_training["result"]
    calls: list[tuple[int, int]] = []
    again = cached_scene_model(
        SCENE,
        cache_dir=first_training["dir"],
        progress=lambda d, t: calls.append((d, t)),
        **TINY,
    )
    assert again.from_cache and again.path == first.path and calls == []
    rows = feature_rows(first.model)
    np.testing.assert_array_equal(again.model.predict_proba(rows), first.model.predict_proba(rows))
    assert again.model.predict(rows) == first.model.predict(rows)


def test_a_changed_scene_file_is_trained_again(tmp_path, trainer):
    cache = tmp_path / "cache"
    original = tmp_path / "stack.toml"
    shutil.copy(SCENES_DIR / f"{SCENE}.toml", original)
    first = cached_scene_model(original, cache_dir=cache, **TINY)
    assert len(trainer) == 1 and not first.from_cache

    # the same bytes elsewhere are the same scene
    moved = tmp_path / "elsewhere" / "stack.toml"
    moved.parent.mkdir()
    shutil.copy(original, moved)
    assert cached_scene_model(moved, cache_dir=cache, **TINY).from_cache
    assert len(trainer) == 1

    # the top sample one millimetre wider: another key, another training
    changed = tmp_path / "wider.toml"
    text = original.read_text()
    assert text.count("radius_mm = 14.0") == 1
    changed.write_text(text.replace("radius_mm = 14.0", "radius_mm = 15.0"))
    second = cached_scene_model(changed, cache_dir=cache, **TINY)
    assert len(trainer) == 2 and not second.from_cache and second.path != first.path
    assert cached_scene_model(original, cache_dir=cache, **TINY).from_cache
    assert cached_scene_model(changed, cache_dir=cache, **TINY).from_cache
    assert len(trainer) == 2


def test_the_key_changes_with_every_training_parameter_and_the_code(tmp_path, monkeypatch):
    base = scene_model_key(SCENE, **TINY)
    assert base == scene_model_key(SCENE, **TINY)  # stable (two loads of the scene)
    others = {
        scene_model_key(SCENE, seed=1, **TINY),
        scene_model_key(SCENE, kind="mlp", **TINY),
        scene_model_key(SCENE, per_material=9, per_edge=0),
        scene_model_key(SCENE, per_material=8, per_edge=1),
        scene_model_key("materials", **TINY),
        scene_model_key(SCENE),
    }
    assert base not in others and len(others) == 6

    code = tmp_path / "simulator.py"
    code.write_text("STIFFNESS = 1.0\n")
    sources = model_cache.training_sources()
    assert {p.name for p in sources} >= {"scene_model.py", "bench.py", "features.py", "models.py"}
    assert "materials.toml" in {p.name for p in sources}
    monkeypatch.setattr(model_cache, "training_sources", lambda: [*sources, code])
    before = scene_model_key(SCENE, **TINY)
    code.write_text("STIFFNESS = 1.1\n")
    assert scene_model_key(SCENE, **TINY) != before


def test_the_key_changes_with_a_library_version(monkeypatch):
    before = scene_model_key(SCENE, **TINY)
    real = model_cache._version
    monkeypatch.setattr(
        model_cache, "_version", lambda name: "0.0" if name == "scikit-learn" else real(name)
    )
    assert scene_model_key(SCENE, **TINY) != before


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_a_corrupt_cache_file_is_removed_and_trained_again(tmp_path, trainer, caplog, damage):
    cache = tmp_path / "cache"
    path = cached_scene_model(SCENE, cache_dir=cache, **TINY).path
    assert path is not None and len(trainer) == 1
    whole = path.read_bytes()
    path.write_bytes(
        {"garbage": os.urandom(4096), "truncated": whole[: len(whole) // 2], "empty": b""}[damage]
    )
    with caplog.at_level(logging.WARNING, logger="app.classifiers.model_cache"):
        result = cached_scene_model(SCENE, cache_dir=cache, **TINY)
    assert len(trainer) == 2 and not result.from_cache and result.path == path
    assert "unusable" in caplog.text
    rows = feature_rows(result.model)
    assert load(path).predict(rows) == result.model.predict(rows)  # a whole file again
    assert cached_scene_model(SCENE, cache_dir=cache, **TINY).from_cache


def test_a_model_of_another_kind_under_the_key_is_trained_again(
    tmp_path, trainer, caplog, first_training
):
    cache = tmp_path / "cache"
    path = cache_path(SCENE, kind="mlp", cache_dir=cache, **TINY)
    save(first_training["result"].model, path)  # an svm where an mlp belongs
    with caplog.at_level(logging.WARNING, logger="app.classifiers.model_cache"):
        result = cached_scene_model(SCENE, kind="mlp", cache_dir=cache, **TINY)
    assert not result.from_cache and "holds a svm, not a mlp" in caplog.text
    assert [call["kind"] for call in trainer] == ["mlp"]


def test_an_unwritable_cache_folder_still_gives_a_model(tmp_path, trainer, caplog):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache folder would go (even root cannot mkdir)")
    cache = blocker / "delineate" / "models"
    with caplog.at_level(logging.WARNING, logger="app.classifiers.model_cache"):
        result = cached_scene_model(SCENE, cache_dir=cache, **TINY)
        again = cached_scene_model(SCENE, cache_dir=cache, **TINY)
    assert not result.from_cache and result.path is None
    assert not again.from_cache and len(trainer) == 2  # no cache: trained each time
    assert "cannot cache the classifier" in caplog.text
    assert result.model.predict(feature_rows(result.model))


def test_the_cache_keeps_the_most_recently_used_entries(tmp_path, trainer):
    cache = tmp_path / "cache"
    paths = []
    long_ago = time.time() - 10_000
    for seed in range(MAX_ENTRIES + 2):
        path = cached_scene_model(SCENE, seed=seed, cache_dir=cache, **TINY).path
        assert path is not None
        os.utime(path, (long_ago + seed, long_ago + seed))  # written in this order
        paths.append(path)
    kept = sorted(cache.glob("*.skops"))
    assert kept == sorted(paths[2:])  # the two oldest went
    assert cached_scene_model(SCENE, seed=2, cache_dir=cache, **TINY).from_cache  # used now
    cached_scene_model(SCENE, seed=99, cache_dir=cache, **TINY)
    assert paths[2].exists() and not paths[3].exists()
    assert len(list(cache.glob("*.skops"))) == MAX_ENTRIES
    assert len(trainer) == MAX_ENTRIES + 3


def test_prune_removes_temporary_files_left_by_killed_writes(tmp_path):
    stale, fresh = tmp_path / ".a.skops.1.partial", tmp_path / ".b.skops.2.partial"
    stale.write_bytes(b"half")
    fresh.write_bytes(b"being written")
    two_hours_ago = time.time() - 2 * 3600
    os.utime(stale, (two_hours_ago, two_hours_ago))
    assert prune(tmp_path) == [stale]
    assert fresh.exists()


def test_the_cache_folder_follows_xdg_cache_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "delineate" / "models"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")  # ignored, as the spec says
    assert default_cache_dir() == Path.home() / ".cache" / "delineate" / "models"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert default_cache_dir() == Path.home() / ".cache" / "delineate" / "models"


def test_the_test_run_never_caches_into_the_users_home():
    assert Path(os.environ["XDG_CACHE_HOME"]).is_relative_to(os.environ["DELINEATE_TEST_RUN_DIR"])


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_training_progress_rewrites_one_line_on_a_terminal():
    out = Terminal()
    report = training_progress(out)
    for done in range(121):
        report(done, 120)
    text = out.getvalue()
    assert text.count("\r") == 121 and text.count("\n") == 1 and text.endswith("120/120 probes\n")
    assert text.split("\r")[41] == f"{TRAINING_LABEL}: 40/120 probes"


def test_training_progress_prints_every_tenth_elsewhere():
    out = io.StringIO()
    report = training_progress(out)
    for done in range(121):
        report(done, 120)
    lines = out.getvalue().splitlines()
    assert lines == [f"{TRAINING_LABEL}: {12 * k}/120 probes" for k in range(11)]
    out = io.StringIO()
    report = training_progress(out)
    for done in range(8):
        report(done, 7)  # fewer probes than tenths: each once
    assert [line.split(": ")[-1] for line in out.getvalue().splitlines()] == [
        f"{done}/7 probes" for done in range(8)
    ]


def test_serve_uses_the_cached_classifier(tmp_path, first_training, monkeypatch):
    """``delineate serve`` on the simulated bench with its classifier in the cache: it
    says so, trains nothing and starts the console."""
    cache_home = tmp_path / "cache-home"
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache_home))
    # what serve's default training would cache, stood in for by the tiny model
    path = cache_path(SCENE)
    assert path.parent == cache_home / "delineate" / "models"
    save(first_training["result"].model, path)
    exe = Path(sys.executable).with_name("delineate")
    serve = subprocess.Popen(
        [str(exe), "serve", "--scene", SCENE, "--port", "0", "--session", str(tmp_path / "s")],
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "stderr.txt").open("w"),
        text=True,
        cwd=ROOT,
        env={**os.environ, "XDG_CACHE_HOME": str(cache_home)},
    )
    try:
        assert serve.stdout is not None
        before: list[str] = []
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            line = serve.stdout.readline()
            if not line or line.startswith("delineate console: http://"):
                break
            before.append(line)
        else:
            pytest.fail(f"serve printed no URL within 180 s: {before}")
        assert line.startswith("delineate console: http://"), (
            before,
            (tmp_path / "stderr.txt").read_text()[-3000:],
        )
        assert f"using the cached classifier ({path})\n" in before
        assert not any(TRAINING_LABEL in b for b in before)
        banner: list[str] = []  # the keys, the camera pose, the classifier, the session
        while not banner or (banner[-1] and not banner[-1].startswith("  session:")):
            banner.append(serve.stdout.readline())  # ("" at the end of the output)
        assert f"  classifier: trained on the simulator (pla15, pla5, tpu), read from {path}\n" in (
            banner
        )
    finally:
        serve.send_signal(signal.SIGTERM)
        try:
            serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            serve.kill()
            serve.wait()
    assert serve.returncode == 0, (tmp_path / "stderr.txt").read_text()[-3000:]
