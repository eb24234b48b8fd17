"""Material classifiers: scikit-learn pipelines per sensor set, trained, evaluated, saved.

Sensor sets (feature names from ``analysis.features``):

* ``force``: stiffness, indentation, smoothness;
* ``mic_left`` / ``mic_right``: the 12 MFCCs of one microphone;
* ``audio``: both microphones; ``all``: force and audio.

Models are ``StandardScaler`` + an RBF ``SVC`` with sigmoid-calibrated probabilities (``svm``) or
``StandardScaler`` + ``MLPClassifier`` (``mlp``). They are saved with skops (not
pickle) together with their feature names, classes, sensor set and library versions.
A model file is data, never code: loading accepts exactly the types delineate's own
saved models hold (skops' default-trusted scikit-learn and numpy types and
``SAVED_MODEL_TYPES``), plus those a registered classifier kind declares, refuses
anything else by name before a single object is built, and checks the payload's
fields; predicting refuses data whose features do not match.

More kinds plug in without editing the application: a plug-in module (see
``analysis.planning.load_plugins``: the ``delineate.plans`` entry points or
``$DELINEATE_PLUGINS``) calls ``register_classifier("name", trusted=(...))`` on a factory
``(seed) -> scikit-learn classifier``; ``delineate train --model name`` then trains it,
and ``--model FILE`` loads what it saved (docs/EXTENDING.md).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from analysis.features import FORCE_FEATURES, mfcc_names

ModelKind = Literal["svm", "mlp"]
SensorSet = Literal["force", "mic_left", "mic_right", "audio", "all"]
SENSOR_SETS: tuple[str, ...] = ("force", "mic_left", "mic_right", "audio", "all")
MODEL_KINDS: tuple[str, ...] = ("svm", "mlp")
"""The built-in kinds; ``classifier_kinds()`` adds the registered ones."""
FORMAT_VERSION = 1
SAVED_MODEL_TYPES: frozenset[str] = frozenset(
    {
        "sklearn.calibration._CalibratedClassifier",
        "sklearn.calibration._SigmoidCalibration",
        "sklearn.neural_network._stochastic_optimizers.AdamOptimizer",
    }
)
"""The types a model ``train`` saves holds beyond those skops trusts by default (the test
suite checks this list against what every built-in kind and sensor set writes). A file
holding any other type (``numpy.lib.npyio.DataSource``, whose clean-up deletes a
directory of the file's choosing, say) is refused unread."""

ClassifierFactory = Callable[[int], Any]
"""``(seed) -> an unfitted scikit-learn classifier`` with ``predict_proba``."""


class ModelError(ValueError):
    """A model cannot be trained, loaded or applied (the message says why)."""


@dataclass(frozen=True)
class ClassifierKind:
    """A registered classifier kind: its factory and the types its saved files may hold
    beyond scikit-learn's and numpy's (fully qualified names, e.g. ``mylab.models.Knn``)."""

    name: str
    factory: ClassifierFactory
    trusted: tuple[str, ...] = ()


CLASSIFIERS: dict[str, ClassifierKind] = {}


def register_classifier(
    name: str, *, trusted: Sequence[str] = ()
) -> Callable[[ClassifierFactory], ClassifierFactory]:
    """Decorator registering a classifier factory ``(seed) -> estimator`` as kind ``name``.

    The estimator is put after a ``StandardScaler`` in the model's pipeline, so it sees
    standardised features. ``trusted`` lists the types (beyond scikit-learn and numpy)
    that a saved model of this kind contains, which ``load`` will then accept."""
    if not name or not name.isidentifier():
        raise ModelError(f"a classifier kind needs an identifier-like name, got {name!r}")

    def decorate(factory: ClassifierFactory) -> ClassifierFactory:
        if name in CLASSIFIERS and CLASSIFIERS[name].factory is not factory:
            raise ModelError(f"classifier kind {name!r} is already registered")
        CLASSIFIERS[name] = ClassifierKind(name, factory, tuple(trusted))
        return factory

    return decorate


def classifier_kinds() -> list[str]:
    """Every classifier kind: the built-ins and those of the plug-ins (loaded on call)."""
    from analysis.planning import load_plugins

    load_plugins()
    return list(CLASSIFIERS)


@register_classifier("svm")
def _svm(seed: int) -> Any:
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.svm import SVC

    # Probabilities by Platt scaling over internal folds (SVC's own `probability`
    # option is deprecated in scikit-learn 1.9).
    return CalibratedClassifierCV(
        SVC(kernel="rbf", C=10.0, gamma="scale", random_state=seed),
        method="sigmoid",
        cv=3,
        ensemble=False,  # pyright: ignore[reportArgumentType]
    )


@register_classifier("mlp")
def _mlp(seed: int) -> Any:
    from sklearn.neural_network import MLPClassifier

    return MLPClassifier(
        hidden_layer_sizes=(64, 32), max_iter=3000, random_state=seed, early_stopping=False
    )


def feature_names(sensors: str, channels: tuple[str, str] = ("left", "right")) -> list[str]:
    """Feature columns of a sensor set, in model order."""
    left, right = mfcc_names(channels[0]), mfcc_names(channels[1])
    table = {
        "force": list(FORCE_FEATURES),
        "mic_left": left,
        "mic_right": right,
        "audio": left + right,
        "all": list(FORCE_FEATURES) + left + right,
    }
    if sensors not in table:
        raise ModelError(f"unknown sensor set {sensors!r}; choose one of {', '.join(SENSOR_SETS)}")
    return table[sensors]


def make_pipeline(kind: str, seed: int = 0):
    """An untrained scaling + classifier pipeline of a registered kind."""
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler

    if kind not in CLASSIFIERS:
        kinds = classifier_kinds()
        if kind not in CLASSIFIERS:
            raise ModelError(
                f"unknown model {kind!r}; choose one of {', '.join(kinds)} (more kinds come "
                "from plug-ins: docs/EXTENDING.md)"
            )
    classifier = CLASSIFIERS[kind].factory(seed)
    if not hasattr(classifier, "predict_proba"):
        raise ModelError(f"classifier kind {kind!r} gives no probabilities (predict_proba)")
    return Pipeline([("scale", StandardScaler()), ("classify", classifier)])


@dataclass(frozen=True)
class Metrics:
    """How a model did: held-out accuracy, cross-validation, per-class recall, confusion."""

    accuracy: float
    cv_accuracy_mean: float
    cv_accuracy_sd: float
    per_class_recall: dict[str, float]
    confusion: list[list[int]]
    """Rows: true class, columns: predicted class, in ``classes`` order."""
    classes: list[str]
    n_train: int
    n_test: int

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class Model:
    """A trained pipeline and everything needed to apply it safely."""

    pipeline: Any
    kind: str
    sensors: str
    feature_names: list[str]
    classes: list[str]
    versions: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)

    def matrix(self, rows: Sequence[Mapping[str, float]]) -> np.ndarray:
        """(N, F) features in model order; ``ModelError`` naming missing features."""
        missing = sorted({n for row in rows for n in self.feature_names if n not in row})
        if missing:
            shown = ", ".join(missing[:6]) + (" ..." if len(missing) > 6 else "")
            raise ModelError(
                f"the {self.kind}/{self.sensors} model needs features the data lacks: {shown}"
            )
        return np.array([[float(row[n]) for n in self.feature_names] for row in rows])

    def predict_proba(self, rows: Sequence[Mapping[str, float]]) -> np.ndarray:
        """Class probabilities (N, C) in ``classes`` order."""
        return np.asarray(self.pipeline.predict_proba(self.matrix(rows)))

    def predict(self, rows: Sequence[Mapping[str, float]]) -> list[str]:
        """Most probable class per row."""
        probabilities = self.predict_proba(rows)
        return [self.classes[i] for i in probabilities.argmax(axis=1)]


def _versions() -> dict[str, str]:
    import sklearn

    return {"scikit-learn": sklearn.__version__, "numpy": np.__version__, "format": "1"}


def train(
    rows: Sequence[Mapping[str, float]],
    labels: Sequence[str],
    *,
    kind: str = "svm",
    sensors: str = "all",
    seed: int = 0,
    test_fraction: float = 0.25,
    cv_folds: int = 5,
    channels: tuple[str, str] = ("left", "right"),
) -> tuple[Model, Metrics]:
    """Fit a model on a stratified split and evaluate it.

    Returns the model refitted on all the data and the metrics of the held-out split
    plus stratified k-fold cross-validation on the training part.
    """
    from sklearn.metrics import confusion_matrix, recall_score
    from sklearn.model_selection import StratifiedKFold, cross_val_score, train_test_split

    model, x = _untrained(rows, labels, kind, sensors, seed, channels, min_per_class=4)
    classes = model.classes
    y = np.asarray(labels)
    x_train, x_test, y_train, y_test = train_test_split(
        x, y, test_size=test_fraction, stratify=y, random_state=seed
    )
    folds = max(2, min(cv_folds, int(min(np.unique(y_train, return_counts=True)[1]))))
    cv = cross_val_score(
        make_pipeline(kind, seed),
        x_train,
        y_train,
        cv=StratifiedKFold(folds, shuffle=True, random_state=seed),
    )
    held_out = make_pipeline(kind, seed).fit(x_train, y_train)
    predicted = held_out.predict(x_test)
    recall = np.atleast_1d(
        recall_score(
            y_test,
            predicted,
            labels=classes,
            average=None,  # pyright: ignore[reportArgumentType]
            zero_division=0,  # pyright: ignore[reportArgumentType]
        )
    )
    metrics = Metrics(
        accuracy=float(np.mean(predicted == y_test)),
        cv_accuracy_mean=float(cv.mean()),
        cv_accuracy_sd=float(cv.std()),
        per_class_recall={c: float(r) for c, r in zip(classes, recall)},
        confusion=confusion_matrix(y_test, predicted, labels=classes).tolist(),
        classes=classes,
        n_train=int(len(y_train)),
        n_test=int(len(y_test)),
    )
    model.pipeline.fit(x, y)
    model.metrics = metrics.as_dict()
    return model, metrics


def fit(
    rows: Sequence[Mapping[str, float]],
    labels: Sequence[str],
    *,
    kind: str = "svm",
    sensors: str = "all",
    seed: int = 0,
    channels: tuple[str, str] = ("left", "right"),
) -> Model:
    """A model fitted on every row, with no split and no cross-validation: for data
    whose test set lies elsewhere (``evaluate`` it there). ``ModelError`` as ``train``."""
    model, x = _untrained(rows, labels, kind, sensors, seed, channels)
    model.pipeline.fit(x, np.asarray(labels))
    return model


def _untrained(
    rows: Sequence[Mapping[str, float]],
    labels: Sequence[str],
    kind: str,
    sensors: str,
    seed: int,
    channels: tuple[str, str],
    *,
    min_per_class: int = 1,
) -> tuple[Model, np.ndarray]:
    """A model of ``kind`` on ``sensors``, not yet fitted, and the (N, F) feature matrix
    of ``rows``; ``ModelError`` for mismatched labels, one class, a class with fewer than
    ``min_per_class`` rows or a bad feature."""
    names = feature_names(sensors, channels)
    if len(rows) != len(labels):
        raise ModelError(f"{len(rows)} feature rows but {len(labels)} labels")
    classes = sorted(set(labels))
    if len(classes) < 2:
        raise ModelError(f"training needs at least two classes (got {classes})")
    counts = {c: list(labels).count(c) for c in classes}
    if min(counts.values()) < min_per_class:
        raise ModelError(
            f"every class needs at least {min_per_class} probes to train and test: {counts}"
        )
    model = Model(make_pipeline(kind, seed), kind, sensors, names, classes, _versions())
    x = model.matrix(rows)
    if not np.isfinite(x).all():
        raise ModelError("some features are NaN or infinite; check the probes' stop reasons")
    return model, x


@dataclass(frozen=True)
class Evaluation:
    """How a trained model did on probes it never saw (another sample, another session)."""

    accuracy: float
    standard_error: float
    """Binomial standard error of ``accuracy``, sqrt(p (1 − p) / n)."""
    confusion: list[list[int]]
    """Rows: true class, columns: predicted class, in ``classes`` order."""
    classes: list[str]
    n: int


def evaluate(
    model: Model, rows: Sequence[Mapping[str, float]], labels: Sequence[str]
) -> Evaluation:
    """Accuracy and confusion of ``model`` on ``rows`` labelled ``labels``; a label the
    model never learnt counts as wrong (``ModelError`` when there is nothing to score)."""
    from sklearn.metrics import confusion_matrix

    if len(rows) != len(labels) or not rows:
        raise ModelError(f"{len(rows)} feature rows and {len(labels)} labels to evaluate")
    predicted = np.asarray(model.predict(rows))
    truth = np.asarray(labels)
    p = float(np.mean(predicted == truth))
    classes = sorted(set(model.classes) | set(labels))
    return Evaluation(
        accuracy=p,
        standard_error=float(np.sqrt(p * (1.0 - p) / len(labels))),
        confusion=confusion_matrix(truth, predicted, labels=classes).tolist(),
        classes=classes,
        n=len(labels),
    )


def save(model: Model, path: Path) -> Path:
    """Write ``model`` with skops; the metadata travels in the same file."""
    import skops.io as sio

    payload = {
        "format_version": FORMAT_VERSION,
        "pipeline": model.pipeline,
        "kind": model.kind,
        "sensors": model.sensors,
        "feature_names": list(model.feature_names),
        "classes": list(model.classes),
        "versions": dict(model.versions),
        "metrics": _plain(model.metrics),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    # atomically: a crash leaves the old file or the new one, never half of either
    temporary = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        sio.dump(payload, temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def load(path: Path) -> Model:
    """Read a model saved by :func:`save`. Refuses (``ModelError``, naming the file and the
    first offending type or field) a file that holds any type beyond what delineate's
    models hold (``SAVED_MODEL_TYPES``, and those registered classifier kinds declare;
    plug-ins are loaded first), or whose payload is not a delineate model."""
    import skops.io as sio

    from analysis.model_archive import ArchiveError, ArchiveRefused, check_archive

    try:
        if not path.is_file():
            raise ModelError(f"no model file at {path}")
        check_archive(path)
        untrusted = sio.get_untrusted_types(file=path)
    except ModelError:
        raise
    except ArchiveRefused as error:
        raise ModelError(f"{path} is refused unread: {error}") from None
    except ArchiveError as error:
        raise ModelError(f"{path} is not a skops model file: {error}") from None
    except PermissionError:
        raise ModelError(f"{path}: cannot read the model file (permission denied)") from None
    except Exception as error:
        raise ModelError(f"{path} is not a skops model file: {error}") from None
    allowed = set(SAVED_MODEL_TYPES)
    if any(t not in allowed for t in untrusted):
        classifier_kinds()
        allowed |= {t for kind in CLASSIFIERS.values() for t in kind.trusted}
    unexpected = [t for t in untrusted if t not in allowed]
    if unexpected:
        more = f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
        raise ModelError(
            f"{path} holds the type {unexpected[0]}{more}, which delineate's models never "
            "contain: refused unread (a model file is data, not code; a plug-in classifier "
            "kind must declare its own types: register_classifier(..., trusted=...))"
        )
    try:
        payload = sio.load(path, trusted=list(untrusted))
    except Exception as error:
        raise ModelError(f"{path}: the model file is corrupt: {error}") from None
    model = _model_from_payload(path, payload)
    try:
        _check_estimators(path, model)
        _check_predicts(path, model)
    except ModelError:
        raise
    except Exception as error:  # a crafted object that breaks the checks themselves
        raise ModelError(
            f"{path}: the model cannot be checked ({type(error).__name__}: {error}); refused"
        ) from None
    return model


def _estimator_types(estimator: Any) -> dict[str, str]:
    """The class of ``estimator`` and of each estimator among its parameters, by
    parameter path (``""`` for itself)."""
    from sklearn.base import BaseEstimator

    def name(value: Any) -> str:
        return f"{type(value).__module__}.{type(value).__qualname__}"

    found = {"": name(estimator)}
    if isinstance(estimator, BaseEstimator):
        for key, value in estimator.get_params(deep=True).items():
            if isinstance(value, BaseEstimator):
                found[key] = name(value)
    return found


def _check_estimators(path: Path, model: Model) -> None:
    """Refuse a pipeline that is not exactly what ``train`` builds for the model's
    kind: a ``StandardScaler`` then that kind's classifier, every estimator inside of the
    same class (a LogisticRegression labelled ``svm`` is not an SVM)."""
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler

    if model.kind not in CLASSIFIERS and model.kind not in classifier_kinds():
        raise ModelError(
            f"{path}: the model's kind {model.kind!r} is none delineate trains "
            f"({', '.join(CLASSIFIERS)})"
        )
    pipeline = model.pipeline
    steps = getattr(pipeline, "steps", None)
    if (
        type(pipeline) is not Pipeline
        or not isinstance(steps, list)
        or len(steps) != 2
        or type(steps[0][1]) is not StandardScaler
    ):
        raise ModelError(
            f"{path}: the model is not a StandardScaler and a classifier, as train writes"
        )
    reference = CLASSIFIERS[model.kind].factory(0)
    expected = _estimator_types(reference)
    found = _estimator_types(steps[1][1])
    # what predicts is the fitted copies (a calibrated SVM's calibrated_classifiers_), not
    # the template among the parameters: each must be of the template's class too
    template = expected.get("estimator")
    for k, fitted in enumerate(getattr(steps[1][1], "calibrated_classifiers_", None) or []):
        inner = getattr(fitted, "estimator", None)
        name = f"{type(inner).__module__}.{type(inner).__qualname__}"
        if template is not None and name != template:
            raise ModelError(
                f"{path}: a '{model.kind}' model's fitted classifier {k} is {name}, where "
                f"train writes {template}"
            )
    if found != expected:
        wrong = next(
            k for k in sorted(set(expected) | set(found)) if found.get(k) != expected.get(k)
        )
        raise ModelError(
            f"{path}: a '{model.kind}' model's classifier{' ' + wrong if wrong else ''} is "
            f"{found.get(wrong, 'missing')}, where train writes {expected.get(wrong, 'none')}"
        )


PROBE_BATCH = 8
"""Rows of the synthetic batch a loaded model must classify before it is accepted."""


def _check_predicts(path: Path, model: Model) -> None:
    """Refuse a model that cannot classify a small synthetic batch of its feature width
    (rows around its scaler's mean): one whose fitted internals were altered fails here,
    not at its first use on a bench."""
    width = len(model.feature_names)
    scaler = model.pipeline.steps[0][1]
    mean = np.asarray(getattr(scaler, "mean_", np.zeros(width)), dtype=float)
    scale = np.asarray(getattr(scaler, "scale_", np.ones(width)), dtype=float)
    for name, values in (("mean", mean), ("scale", scale)):
        if values.shape != (width,) or not np.isfinite(values).all():
            raise ModelError(
                f"{path}: the model's scaler {name} is not {width} finite numbers "
                f"(shape {values.shape}); it cannot be used"
            )
    rng = np.random.default_rng(0)
    try:
        batch = mean + scale * rng.standard_normal((PROBE_BATCH, width))
        batch[0] = mean
        probabilities = np.asarray(model.pipeline.predict_proba(batch), dtype=float)
    except Exception as error:
        raise ModelError(
            f"{path}: the model fails on a test batch of {width} features "
            f"({type(error).__name__}: {error}); it cannot be used"
        ) from None
    if probabilities.shape != (PROBE_BATCH, len(model.classes)):
        raise ModelError(
            f"{path}: the model gives probabilities of shape {probabilities.shape} for "
            f"{PROBE_BATCH} probes of {len(model.classes)} classes; it cannot be used"
        )
    if (
        not np.isfinite(probabilities).all()
        or (probabilities < -1e-9).any()
        or not np.allclose(probabilities.sum(axis=1), 1.0, atol=1e-3)
    ):
        raise ModelError(
            f"{path}: the model's probabilities on a test batch are not probabilities "
            "(not finite, negative, or not summing to 1); it cannot be used"
        )


def _model_from_payload(path: Path, payload: Any) -> Model:
    """The model a loaded payload describes, each field checked (``ModelError``)."""
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path} is not a delineate model (format {FORMAT_VERSION})")

    def field_of(name: str, kind: type) -> Any:
        if name not in payload:
            raise ModelError(f"{path}: the model lacks its '{name}' field")
        value = payload[name]
        if not isinstance(value, kind):
            raise ModelError(
                f"{path}: the model's '{name}' is a {type(value).__name__}, not a {kind.__name__}"
            )
        return value

    kind = field_of("kind", str)
    sensors = field_of("sensors", str)
    names = field_of("feature_names", list)
    classes = field_of("classes", list)
    versions = field_of("versions", dict)
    metrics = field_of("metrics", dict)
    pipeline = payload.get("pipeline")
    if sensors not in SENSOR_SETS:
        raise ModelError(
            f"{path}: unknown sensor set {sensors!r} (one of {', '.join(SENSOR_SETS)})"
        )
    if not names or not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
        raise ModelError(f"{path}: the model's feature names are not distinct names")
    expected = len(feature_names(sensors))
    if len(names) != expected:
        raise ModelError(
            f"{path}: a '{sensors}' model has {expected} features, this one names {len(names)}"
        )
    if len(classes) < 2 or not all(isinstance(c, str) and c for c in classes):
        raise ModelError(f"{path}: the model's classes are not two or more material names")
    if len(set(classes)) != len(classes):
        raise ModelError(f"{path}: the model names a class twice")
    if not hasattr(pipeline, "predict_proba"):
        raise ModelError(f"{path}: the model's pipeline gives no probabilities (predict_proba)")
    fitted = getattr(pipeline, "n_features_in_", len(names))
    if fitted != len(names):
        raise ModelError(
            f"{path}: the pipeline takes {fitted} features, the model names {len(names)}"
        )
    fitted_classes = [str(c) for c in getattr(pipeline, "classes_", classes)]
    if fitted_classes != [str(c) for c in classes]:
        raise ModelError(
            f"{path}: the pipeline's classes {fitted_classes} are not the model's {classes}"
        )
    return Model(
        pipeline=pipeline,
        kind=kind,
        sensors=sensors,
        feature_names=list(names),
        classes=list(classes),
        versions={str(k): str(v) for k, v in versions.items()},
        metrics=dict(metrics),
    )


def is_loadable(path: Path) -> str | None:
    """``None`` if ``path`` is a model :func:`load` accepts, else the reason it refuses it
    (what ``review`` and ``serve`` check before they offer a file)."""
    try:
        load(path)
    except ModelError as error:
        return str(error)
    return None
