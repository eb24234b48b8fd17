"""Material classifiers on small simulated sets: training, saving, refusing bad input."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.features import audio_window, probe_features
from analysis.models import (
    SAVED_MODEL_TYPES,
    ModelError,
    feature_names,
    is_loadable,
    load,
    save,
    train,
)
from hardware.sim.bench import SimBench
from hardware.sim.noise import noise_profile
from tests.conftest import probe_at, raster_points

# One worker: its tests share the trained models.
pytestmark = pytest.mark.xdist_group("models")

MATERIALS = ("pla15", "tpu", "porcine")


@pytest.fixture(scope="module")
def dataset():
    bench = SimBench("materials", seed=11, noise=noise_profile("ideal"))
    bench.home()
    rows, labels = [], []
    for name in MATERIALS:
        for x, y in raster_points(bench.scene.sample(name).center_xy_mm, n=4, step_mm=2.0):
            trace = probe_at(bench, x, y)
            t0, t1 = audio_window(trace)
            clip = bench.audio.clip(t0, t1)
            rows.append(probe_features(trace, clip))
            labels.append(name)
    return rows, labels


@pytest.mark.parametrize("kind", ["svm", "mlp"])
@pytest.mark.parametrize("sensors", ["force", "mic_left", "mic_right", "audio", "all"])
def test_models_separate_the_materials(dataset, kind, sensors, tmp_path):
    """Each sensor set alone tells these three materials apart on noise-free physics (the
    ideal profile: what the pipeline must get right before any noise), on held-out
    probes and in stratified cross-validation."""
    rows, labels = dataset
    model, metrics = train(rows, labels, kind=kind, sensors=sensors, seed=0)
    assert metrics.classes == sorted(MATERIALS)
    assert metrics.accuracy >= 0.9
    assert metrics.cv_accuracy_mean >= 0.85 and 0 <= metrics.cv_accuracy_sd < 0.2
    assert all(recall >= 0.75 for recall in metrics.per_class_recall.values())
    assert np.array(metrics.confusion).sum() == metrics.n_test
    assert model.predict(rows[:1]) == [labels[0]]
    probabilities = model.predict_proba(rows)
    assert probabilities.shape == (len(rows), 3)
    assert np.allclose(probabilities.sum(axis=1), 1.0)
    assert saved_types(model, tmp_path) <= SAVED_MODEL_TYPES  # what load() trusts


def saved_types(model, folder) -> set[str]:
    """The types skops would not trust by default in ``model`` saved as a file."""
    import skops.io as sio

    return set(sio.get_untrusted_types(file=save(model, folder / "types.skops")))


def test_the_trusted_types_are_exactly_what_train_saves(dataset, tmp_path):
    rows, labels = dataset
    seen: set[str] = set()
    for kind in ("svm", "mlp"):
        model, _ = train(rows, labels, kind=kind, sensors="force", seed=0)
        seen |= saved_types(model, tmp_path)
    assert seen == SAVED_MODEL_TYPES  # no type trusted that no model of ours holds


def test_save_load_round_trip(dataset, tmp_path):
    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="all")
    path = save(model, tmp_path / "model.skops")
    back = load(path)
    assert back.feature_names == model.feature_names and back.classes == model.classes
    assert back.sensors == "all" and "scikit-learn" in back.versions
    assert np.allclose(back.predict_proba(rows), model.predict_proba(rows))
    assert back.metrics["accuracy"] == model.metrics["accuracy"]


def test_mismatched_features_are_refused(dataset):
    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="all")
    force_only = [{k: v for k, v in r.items() if "mfcc" not in k} for r in rows]
    with pytest.raises(ModelError, match="needs features the data lacks: mic_left_mfcc_01"):
        model.predict(force_only)


def test_bad_training_input_is_refused(dataset):
    rows, labels = dataset
    with pytest.raises(ModelError, match="at least two classes"):
        train(rows[:12], labels[:12])
    with pytest.raises(ModelError, match="at least 4 probes"):
        train(rows[:18], labels[:18])  # 16 PLA, 2 TPU
    with pytest.raises(ModelError, match="unknown sensor set"):
        feature_names("thermal")
    with pytest.raises(ModelError, match="unknown model"):
        train(rows, labels, kind="forest")


def test_a_file_that_is_not_a_model_is_refused(tmp_path):
    bad = tmp_path / "model.skops"
    bad.write_bytes(b"not a zip at all")
    with pytest.raises(ModelError, match="not a skops model file"):
        load(bad)
    with pytest.raises(ModelError, match="no model file"):
        load(tmp_path / "missing.skops")


def crafted_model(path, target) -> str:
    """A skops file whose "pipeline" is a numpy ``DataSource`` set to clean up ``target``
    (a directory) when it is collected: what a hostile file in a shared folder could be.
    Returns the type's name as skops reports it."""
    import skops.io as sio
    from numpy.lib import npyio

    source = npyio.DataSource(str(target.parent / "scratch"))
    source._destpath = str(target)
    source._istmpdest = True
    payload = {"format_version": 1, "pipeline": source, "kind": "svm", "sensors": "force"}
    try:
        sio.dump(payload, path)
    finally:
        source._istmpdest = False  # not here, in the test: only in a loader that trusts it
    return next(t for t in sio.get_untrusted_types(file=path) if "DataSource" in t)


def test_a_model_file_that_would_delete_a_directory_is_refused_unread(tmp_path):
    import gc

    target = tmp_path / "precious"
    target.mkdir()
    (target / "data.txt").write_text("keep me")
    path = tmp_path / "evil.skops"
    type_name = crafted_model(path, target)
    with pytest.raises(ModelError, match=f"holds the type {type_name}") as caught:
        load(path)
    gc.collect()
    assert (target / "data.txt").read_text() == "keep me"
    assert str(path) in str(caught.value)
    assert is_loadable(path) is not None


def _resaved(model, tmp_path, **changes):
    """``model`` saved with payload fields changed (``None`` removes one)."""
    import skops.io as sio

    payload = {
        "format_version": 1,
        "pipeline": model.pipeline,
        "kind": model.kind,
        "sensors": model.sensors,
        "feature_names": list(model.feature_names),
        "classes": list(model.classes),
        "versions": dict(model.versions),
        "metrics": {},
    }
    for key, value in changes.items():
        if value is None:
            payload.pop(key)
        else:
            payload[key] = value
    path = tmp_path / "changed.skops"
    sio.dump(payload, path)
    return path


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"kind": None}, "lacks its 'kind' field"),
        ({"classes": "pla15"}, "'classes' is a str, not a list"),
        ({"sensors": "thermal"}, "unknown sensor set 'thermal'"),
        ({"feature_names": ["stiffness_n_per_mm"]}, "has 27 features, this one names 1"),
        ({"classes": ["pla15", "pla15", "tpu"]}, "names a class twice"),
        ({"classes": ["a", "b", "c"]}, "pipeline's classes"),
        ({"pipeline": [1, 2]}, "no probabilities"),
    ],
    ids=["no-kind", "classes-str", "sensors", "features", "twice", "fitted-classes", "pipeline"],
)
def test_a_malformed_model_is_refused_with_the_field_named(dataset, tmp_path, changes, message):
    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="all")
    path = _resaved(model, tmp_path, **changes)
    with pytest.raises(ModelError, match=message):
        load(path)


def test_review_offers_only_the_models_that_load_each_loaded_once(dataset, tmp_path, monkeypatch):
    """Review's model list never waits for a check (the first call queues them), offers
    the good file once checked, and re-classifying uses the model its check loaded: one
    load per file. A file rewritten is checked again."""
    import analysis.models
    from app.console.model_shelf import ModelShelf

    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="force")
    good = save(model, tmp_path / "good.skops")
    crafted_model(tmp_path / "evil.skops", tmp_path)
    (tmp_path / "garbage.skops").write_bytes(b"PK\x03\x04 not really")
    loads: list[str] = []
    real_load = analysis.models.load

    def counted(path):
        loads.append(path.name)
        return real_load(path)

    monkeypatch.setattr(analysis.models, "load", counted)
    shelf = ModelShelf([tmp_path], [])
    changes: list[int] = []
    shelf.on_change(lambda: changes.append(1))
    try:
        assert shelf.wait_checked(60)
        assert [p.name for p in shelf()] == ["good.skops"]
        assert shelf.load(good).classes == model.classes
        with pytest.raises(ModelError, match="DataSource"):
            shelf.load(tmp_path / "evil.skops")
        assert sorted(loads) == ["evil.skops", "garbage.skops", "good.skops"]
        assert len(changes) == 3
        save(model, good)  # rewritten: a new file to check
        import os

        os.utime(good, ns=(1, 1))
        assert shelf.wait_checked(60)
        assert loads.count("good.skops") == 2
        assert [p.name for p in shelf()] == ["good.skops"]
    finally:
        shelf.close()


def _with_array_header(path, shape) -> None:
    """Rewrite the skops file ``path`` so that its ``padding`` array's header declares
    ``shape`` (float64) while its data stays a few bytes: what a crafted file can do."""
    import io
    import json
    import zipfile

    with zipfile.ZipFile(path) as archive:
        members = {info.filename: archive.read(info) for info in archive.infolist()}
    schema = json.loads(members["schema.json"])
    name = schema["content"]["padding"]["file"]
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    members[name] = header.getvalue() + bytes(16)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for member, data in members.items():
            archive.writestr(member, data)


def test_a_model_file_that_would_allocate_gigabytes_is_refused_before_loading(dataset, tmp_path):
    """A small file whose array header declares 1.6 GB, or which names one 1 MiB array a
    hundred times, is refused from its archive alone, with the bound in the message;
    nothing the size of the claim is allocated."""
    import resource

    import skops.io as sio

    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="force")
    base = {
        "format_version": 1,
        "pipeline": model.pipeline,
        "kind": "svm",
        "sensors": "force",
        "feature_names": list(model.feature_names),
        "classes": list(model.classes),
        "versions": {},
        "metrics": {},
    }
    declared = tmp_path / "declared.skops"
    sio.dump({**base, "padding": np.zeros(2)}, declared)
    _with_array_header(declared, (200_000_000,))
    assert declared.stat().st_size < 200_000
    repeated = tmp_path / "repeated.skops"
    sio.dump({**base, "padding": [np.zeros(2**17)] * 100}, repeated)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ModelError, match=r"allocate 1,526 MiB over \d+ arrays, above the 64 MiB"):
        load(declared)
    with pytest.raises(ModelError, match=r"allocate 10\d MiB over 1\d\d arrays"):
        load(repeated)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 50_000  # kB
    assert "refused unread" in (is_loadable(declared) or "")


def test_a_model_of_another_class_than_its_kind_is_refused(dataset, tmp_path):
    """A LogisticRegression labelled ``svm`` works as a classifier but is not what
    ``train`` writes: refused, both classes named."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler

    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="force")
    other = Pipeline([("scale", StandardScaler()), ("classify", LogisticRegression())])
    other.fit(model.matrix(rows), labels)
    path = _resaved(model, tmp_path, pipeline=other)
    with pytest.raises(
        ModelError,
        match=r"'svm' model's classifier is sklearn.linear_model._logistic.LogisticRegression, "
        r"where train writes sklearn.calibration.CalibratedClassifierCV",
    ):
        load(path)


@pytest.mark.parametrize(
    ("alter", "message"),
    [
        ("scale", "scaler scale is not 3 finite numbers"),
        ("calibration", "are not probabilities"),
    ],
)
def test_a_model_with_altered_internals_is_refused_at_load(dataset, tmp_path, alter, message):
    """A model whose fitted numbers were altered passes every field check but cannot
    classify: it is refused when loaded (and so never offered by review), not at its
    first use on a bench."""
    import copy

    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="force")
    pipeline = copy.deepcopy(model.pipeline)
    if alter == "scale":
        pipeline.steps[0][1].scale_ = np.ones(2)
    else:
        for calibrated in pipeline.steps[1][1].calibrated_classifiers_:
            for calibrator in calibrated.calibrators:
                calibrator.a_ = np.nan
    path = _resaved(model, tmp_path, pipeline=pipeline)
    with pytest.raises(ModelError, match=message):
        load(path)
    assert message in (is_loadable(path) or "")


def _loaders(path) -> set[str]:
    import json
    import zipfile

    found: set[str] = set()
    stack = [json.loads(zipfile.ZipFile(path).read("schema.json"))]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            if "__loader__" in item:
                found.add(item["__loader__"])
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return found


def test_only_the_loaders_delineates_models_use_are_read(dataset, tmp_path):
    """Every built-in kind's file uses only ``LOADERS``; a file holding a numpy random
    Generator (its seeding cost is the file's to choose) or a sparse matrix (a compressed
    npz inside) is refused unread, naming it."""
    import copy

    import scipy.sparse
    import skops.io as sio

    from analysis.model_archive import LOADERS

    rows, labels = dataset
    for kind in ("svm", "mlp"):
        model, _ = train(rows, labels, kind=kind, sensors="force")
        assert _loaders(save(model, tmp_path / f"{kind}.skops")) <= LOADERS, kind
    model, _ = train(rows, labels, kind="svm", sensors="force")
    for extra in (np.random.default_rng(0), scipy.sparse.csr_matrix(np.eye(3))):
        path = _resaved(model, tmp_path, pipeline=copy.deepcopy(model.pipeline))
        payload = sio.load(path, trusted=sio.get_untrusted_types(file=path))
        payload["padding"] = extra
        sio.dump(payload, path)
        with pytest.raises(ModelError, match=r"refused unread: it holds a '\w+Node' object"):
            load(path)


def test_a_calibrated_svm_whose_fitted_classifier_was_swapped_is_refused(dataset, tmp_path):
    import copy

    from sklearn.linear_model import LogisticRegression

    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="force")
    pipeline = copy.deepcopy(model.pipeline)
    swapped = LogisticRegression().fit(model.matrix(rows), labels)
    pipeline.steps[1][1].calibrated_classifiers_[0].estimator = swapped
    path = _resaved(model, tmp_path, pipeline=pipeline)
    with pytest.raises(ModelError, match=r"fitted classifier 0 is sklearn\.linear_model"):
        load(path)
