"""metadata.yaml of a bag directory: any content gives the bag's files or a `BagError`.

`resolve_bag_files` is given random ``metadata.yaml`` files (random text and bytes, random YAML
documents, and the real file of a bag with its fields replaced by random YAML values); `read_bag`
the real bag with such a file. The outcome is the bag's files (each an existing file) and its
information, or a `BagError`; never another exception. The directory keeps one good MCAP file,
so a metadata.yaml that names it correctly reads back the messages.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from ude_piezo_control.bag.cdr import FLOAT64, typestore
from ude_piezo_control.bag.errors import BagError
from ude_piezo_control.bag.reader import read_bag, resolve_bag_files
from ude_piezo_control.bag.writer import BagWriter

N = 50

SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True),
    st.text(max_size=12),
    st.sampled_from(
        ['mcap', 'sqlite3', 'bag_0.mcap', '', '.', '..', '/', 'bag_0.mcap\x00', 'missing.mcap']
    ),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=8,
)


class Bag:
    """A real bag directory and its metadata.yaml, with a short repr for reports."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.info = yaml.safe_load((directory / 'metadata.yaml').read_text())[
            'rosbag2_bagfile_information'
        ]

    def __repr__(self) -> str:
        return '<bag directory>'


@pytest.fixture(scope='module')
def bag() -> Iterator[Bag]:
    root = Path(tempfile.mkdtemp(prefix='meta-fuzz-'))
    try:
        with BagWriter(root / 'bag', progress_interval_s=None) as w:
            w.add_topic('/y', 'std_msgs/msg/Float64')
            store = typestore()
            for i in range(N):
                y = store.serialize_cdr(store.types[FLOAT64](data=float(i)), FLOAT64)
                w.write('/y', bytes(y), 1000 + i)
        yield Bag(root / 'bag')
    finally:
        shutil.rmtree(root, ignore_errors=True)


def check_resolved(directory: Path) -> Any:
    try:
        files, info = resolve_bag_files(directory)
    except BagError as exc:
        assert str(exc).startswith(str(exc.path))
        return None
    assert files and all(f.is_file() for f in files)
    assert isinstance(info, dict) and info.get('storage_identifier') == 'mcap'
    return files


def write_meta(directory: Path, content: bytes) -> None:
    (directory / 'metadata.yaml').write_bytes(content)


@given(st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
def test_any_bytes_as_metadata_give_files_or_a_bag_error(bag: Bag, raw: bytes) -> None:
    original = (bag.directory / 'metadata.yaml').read_bytes()
    try:
        write_meta(bag.directory, raw)
        check_resolved(bag.directory)
    finally:
        write_meta(bag.directory, original)


@given(VALUES)
def test_any_yaml_document_gives_files_or_a_bag_error(bag: Bag, document: Any) -> None:
    original = (bag.directory / 'metadata.yaml').read_bytes()
    try:
        write_meta(
            bag.directory, yaml.safe_dump({'rosbag2_bagfile_information': document}).encode()
        )
        check_resolved(bag.directory)
    finally:
        write_meta(bag.directory, original)


FIELDS = [
    'storage_identifier',
    'relative_file_paths',
    'message_count',
    'topics_with_message_count',
    'files',
    'version',
    'duration',
    'starting_time',
]


@pytest.mark.parametrize('field', FIELDS)
def test_one_field_replaced_gives_the_messages_or_a_bag_error(bag: Bag, field: str) -> None:
    original = (bag.directory / 'metadata.yaml').read_bytes()

    @given(VALUES)
    def check(value: Any) -> None:
        info = dict(bag.info)
        info[field] = value
        try:
            write_meta(
                bag.directory, yaml.safe_dump({'rosbag2_bagfile_information': info}).encode()
            )
            if check_resolved(bag.directory) is None:
                return
            try:
                contents = read_bag(bag.directory)
            except BagError:
                return
            assert contents['/y'].values.tolist() == [float(i) for i in range(N)]
        finally:
            write_meta(bag.directory, original)

    check()


@pytest.mark.parametrize(
    'paths',
    [5, True, 'bag_0.mcap', ['bag_0.mcap\x00'], ['/etc/hostname'], {'bag_0.mcap': 1}],
    ids=['int', 'bool', 'str', 'nul', 'absolute', 'mapping'],
)
def test_relative_file_paths_of_the_wrong_kind_give_a_bag_error(bag: Bag, paths: Any) -> None:
    original = (bag.directory / 'metadata.yaml').read_bytes()
    info = {**bag.info, 'relative_file_paths': paths}
    try:
        write_meta(bag.directory, yaml.safe_dump({'rosbag2_bagfile_information': info}).encode())
        with pytest.raises(BagError):
            resolve_bag_files(bag.directory)
    finally:
        write_meta(bag.directory, original)
