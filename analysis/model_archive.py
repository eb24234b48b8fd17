"""What a ``.skops`` model file would cost to load, read from the archive without loading it.

A skops file is a zip: ``schema.json`` describes the object tree and every array (or bytes,
or sparse matrix) is a member the schema names by ``file``. A small file can hold a huge
array (zeros compress ~1000:1), and the schema can name one member many times (each
reference is read and built again), so neither the file's size nor the members' sizes say
what loading costs. :func:`check_archive` adds up what every reference would allocate (a
``.npy`` member by the shape and dtype in its header) and refuses, before anything is built,
a file whose total is above :data:`MAX_MODEL_BYTES`.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MAX_MODEL_BYTES = 64 * 2**20
"""What one model may allocate in arrays and buffers, in bytes (64 MiB). The models
``train`` writes are far below it: an MLP of (64, 32) hidden units on 27 features holds
about 40,000 numbers (0.3 MB with its optimiser's state), and an SVM stores its support
vectors, at most one per training probe: 64 MiB is 300,000 probes of 27 features, where
the report's largest training set is a few thousand."""

MAX_SCHEMA_BYTES = 16 * 2**20
"""The largest ``schema.json`` read (an SVM's is about 0.1 MB)."""

MAX_MEMBERS = 10_000
"""The most members an archive may have (delineate's models have a few dozen)."""


class ArchiveError(ValueError):
    """The archive is not one a delineate model could be (the message says why)."""


class ArchiveRefused(ArchiveError):
    """The archive is a skops file, but one no delineate model could be."""


class ArchiveTooLarge(ArchiveRefused):
    """The archive would allocate more than a delineate model needs."""


LOADERS = frozenset(
    {
        "CachedNode",
        "DictNode",
        "JsonNode",
        "ListNode",
        "NdArrayNode",
        "ObjectNode",
        "RandomStateNode",
        "TupleNode",
        "TypeNode",
    }
)
"""The skops loaders delineate's models use (the MLP's random state included; the test
suite checks every built-in kind's file against it). Others build what a model never
holds, some at a cost the file chooses: ``SparseMatrixNode`` inflates a compressed
``.npz`` of the file's, ``RandomGeneratorNode`` seeds with a pool size of the file's
(quadratic in it)."""


@dataclass(frozen=True)
class ArchiveCost:
    """What loading an archive would allocate: ``bytes`` over ``references`` buffers."""

    bytes: int
    references: int


def _member_bytes(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> int:
    """What building the member ``info`` allocates: a ``.npy`` member its array's bytes
    (by its header, which ``np.load`` trusts), anything else its uncompressed size."""
    size = info.file_size
    if info.filename.endswith(".npy"):
        with archive.open(info) as member:
            try:
                version = np.lib.format.read_magic(member)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(member)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(member)
            except ValueError as error:
                raise ArchiveError(
                    f"the array {info.filename} has a broken header: {error}"
                ) from None
        if dtype.hasobject:
            raise ArchiveError(f"the array {info.filename} holds Python objects")
        size = max(size, math.prod(shape) * dtype.itemsize)
    return size


def _file_references(node: Any) -> Iterator[str]:
    """Every member name the schema tree ``node`` refers to, once per reference;
    ``ArchiveRefused`` at a node of a loader not in ``LOADERS``."""
    stack = [node]
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            loader = item.get("__loader__")
            if loader is not None and loader not in LOADERS:
                raise ArchiveRefused(
                    f"it holds a {str(loader)[:40]!r} object, which delineate's models never do"
                )
            name = item.get("file")
            if isinstance(name, str):
                yield name
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)


def check_archive(path: Path, *, limit: int = MAX_MODEL_BYTES) -> ArchiveCost:
    """What loading the skops file ``path`` would allocate, checked before anything is
    built: ``ArchiveError`` if it is not a zip with a readable ``schema.json``, has more
    than :data:`MAX_MEMBERS` members, refers to a member it lacks, or would allocate more
    than ``limit`` bytes (``ArchiveTooLarge``; the message gives both figures)."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            if len(members) > MAX_MEMBERS:
                raise ArchiveError(f"it has {len(members)} members (a model has a few dozen)")
            by_name = {info.filename: info for info in members}
            schema_info = by_name.get("schema.json")
            if schema_info is None:
                raise ArchiveError("it has no schema.json")
            if schema_info.file_size > MAX_SCHEMA_BYTES:
                raise ArchiveError(
                    f"its schema.json is {schema_info.file_size / 2**20:.0f} MiB "
                    f"(a model's is well under {MAX_SCHEMA_BYTES // 2**20} MiB)"
                )
            try:
                schema = json.loads(archive.read(schema_info))
            except (ValueError, RecursionError) as error:
                raise ArchiveError(f"its schema.json is not JSON: {error}") from None
            cost: dict[str, int] = {}
            total = references = 0
            for name in _file_references(schema):
                info = by_name.get(name)
                if info is None:
                    raise ArchiveError(f"its schema names a member {name!r} it lacks")
                if name not in cost:
                    cost[name] = _member_bytes(archive, info)
                total += cost[name]
                references += 1
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError) as error:
        raise ArchiveError(f"it is not a zip archive: {error}") from None
    except NotImplementedError as error:  # a compression method zipfile lacks
        raise ArchiveError(f"its members cannot be read: {error}") from None
    if total > limit:
        raise ArchiveTooLarge(
            f"loading it would allocate {total / 2**20:,.0f} MiB over {references} arrays, "
            f"above the {limit / 2**20:.0f} MiB any model delineate trains needs"
        )
    return ArchiveCost(bytes=total, references=references)
