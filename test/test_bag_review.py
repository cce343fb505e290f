"""Hostile bags found by an outside review: each gives one error line, never a traceback."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from bag_helpers import ros2_record_layout_bag

from ctsdr_bag.errors import BagError
from ctsdr_bag.layout import parse_metadata

GOOD_HEAD = 'rosbag2_bagfile_information:\n  storage_identifier: mcap\n'


@pytest.mark.parametrize('body', [
    '  version: nine\n',
    '  version: 9\n  topics_with_message_count: [text]\n',
    '  version: 9\n  topics_with_message_count: [{topic_metadata: {name: /a, type: t}, '
    'message_count: many}]\n',
    '  version: 9\n  custom_data: [a, b]\n',
    '  version: 9\n  files: [a.mcap]\n',
    '  version: 9\n  files: [{path: a.mcap, starting_time: 5}]\n',
])
def test_metadata_with_fields_of_the_wrong_kind_is_a_bag_error(body: str) -> None:
    with pytest.raises(BagError, match='metadata.yaml'):
        parse_metadata(GOOD_HEAD + body, 'x/metadata.yaml')


def test_recover_of_a_bag_whose_metadata_lies_about_its_version_is_no_traceback(
        tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    ros2_record_layout_bag(bag, 'mcap', frames=5)
    meta = bag / 'metadata.yaml'
    meta.write_text(meta.read_text().replace('version: 9', 'version: nine'))
    done = subprocess.run([sys.executable, '-m', 'ctsdr_tools.cli', 'bag', 'recover', str(bag)],
                          capture_output=True, text=True, timeout=120)
    assert 'Traceback' not in done.stderr, done.stderr
    assert done.returncode == 0, done.stderr
    assert 'metadata.yaml: missing or unreadable; rebuilt from the files' in done.stdout
    assert 'version: 9' in meta.read_text()
