"""Bags as `ros2 bag record` stores rclpy/rmw_fastrtps messages: up to 7 bytes of undefined
padding after the last field, which rosbags' own deserializer refuses (more than 3).

Every offline tool reads through `ctsdr_bag.reading`, so a padded bag must give the same
results as the same bag without padding: info, reprocess, evaluate, export and plot.
(The player publishes the stored bytes as they are; test_bag_player covers that.)
"""
from __future__ import annotations

import csv
import filecmp
from pathlib import Path

import pytest
from bag_helpers import read_topic
from rosbags.serde import SerdeError

from ctsdr_bag.info import bag_info
from ctsdr_bag.reading import TYPESTORE
from ctsdr_bag.reprocess import reprocess
from ctsdr_bag.trial_data import JOINT_STATE
from ctsdr_tools.cli import main as ctsdr
from evaluation_helpers import write_trial_bag


@pytest.fixture(scope='module')
def bags(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp('padding')
    kwargs = dict(radius_m=0.039, sensitivity=0.9, noise_ue=3.0, steps_m=(0.01, 0.03))
    return (write_trial_bag(base / 'plain', **kwargs),
            write_trial_bag(base / 'padded', rmw_padding=True, **kwargs))


def test_the_fixture_is_padded_as_rosbags_refuses(bags) -> None:
    plain, padded = bags
    extra = {topic: len(read_topic(padded, topic)[0][1]) - len(read_topic(plain, topic)[0][1])
             for topic in ('/joint_states', '/strain')}
    assert extra == {'/joint_states': 4, '/strain': 3}     # as rclpy pads these two
    with pytest.raises(SerdeError):
        TYPESTORE.deserialize_cdr(read_topic(padded, '/joint_states')[0][1], JOINT_STATE)


def test_info_and_reprocess_read_padded_messages(bags, tmp_path: Path) -> None:
    plain, padded = bags
    assert ({t.name: t.count for t in bag_info(padded).topics}
            == {t.name: t.count for t in bag_info(plain).topics})
    reports = [reprocess(bag, tmp_path / bag.name, only_new=True, namespace='/',
                         params={'planned_enabled': True, 'planned_radius_m': 0.039})
               for bag in bags]
    assert not reports[1].refused.get('malformed_message')
    assert reports[1].joint_states == reports[0].joint_states > 0
    assert reports[1].shapes == reports[0].shapes > 50
    for topic in ('/shape_fiber', '/shape', '/tip', '/tip_error', '/shape_error'):
        ours = read_topic(tmp_path / 'padded', topic)
        assert ours and ours == read_topic(tmp_path / 'plain', topic), topic


def test_evaluate_export_and_plot_read_padded_messages(bags, tmp_path: Path, capsys) -> None:
    plain, padded = bags
    tables = []
    for bag in bags:
        assert ctsdr(['evaluate', str(bag)]) == 0
        tables.append(capsys.readouterr().out)
        assert ctsdr(['export', str(bag), '--csv', str(tmp_path / f'csv_{bag.name}')]) == 0
        capsys.readouterr()
    # the table is the same; the trial lines below it name the bag
    rows = [[line for line in table.splitlines() if line.startswith('|')] for table in tables]
    assert rows[0] == rows[1] and '| R39 | plan R39 | 30.0 |' in tables[1]
    assert '- trial-1 (padded): 2 steps from stage rests; no trial events' in tables[1]
    for name in ('frames.csv', 'joint_states.csv', 'strain.csv', 'deployed_shapes.csv'):
        assert filecmp.cmp(tmp_path / 'csv_plain' / name, tmp_path / 'csv_padded' / name,
                           shallow=False), name
    steps = [[{k: v for k, v in row.items() if k != 'bag'}    # the bag's path differs
              for row in csv.DictReader(open(tmp_path / f'csv_{bag.name}' / 'steps.csv'))]
             for bag in bags]
    assert steps[0] == steps[1] and len(steps[1]) == 2
    assert ctsdr(['plot', str(padded), '--out', str(tmp_path / 'plot')]) == 0
    assert len(list((tmp_path / 'plot').glob('*.png'))) == 3
