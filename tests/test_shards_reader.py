"""Shard writer -> reader round trip, sample selection, validation errors, and the sample JSON bytes."""
import dataclasses
import json

import numpy as np
import pytest
from test_train_data_shards import make_sample, random_pose

from ivfc_tools import conventions as cv
from ivfc_tools.errors import IvfcError
from ivfc_tools.shards import ShardError
from ivfc_tools.shards.reader import count_samples, decode_members, iter_shard, split_name
from ivfc_tools.shards.sample import SampleMeta
from ivfc_tools.shards.writer import ShardWriter, encode_sample

from helpers.hostile import write_tar


@pytest.fixture(scope="module")
def samples():
    rng = np.random.default_rng(7)
    out = []
    for i in range(5):
        frame = f"scene_2/{i:04d}"
        s, R, t = random_pose(rng)
        out.append(make_sample(cv.sample_key(frame, 0), frame, 0, i % 6 + 1, s, R, t))
    return out


@pytest.fixture(scope="module")
def shard(samples, tmp_path_factory):
    path = tmp_path_factory.mktemp("shard") / "x-test-000000.tar"
    w = ShardWriter(path)
    for smp in samples:
        w.add(smp.key, encode_sample(smp, half=False))
    w.close()
    return path




def test_round_trip_is_exact(samples, shard):
    got = list(iter_shard(shard))
    assert [k for k, _ in got] == [s.key for s in samples]
    assert count_samples(shard) == 5
    for (key, members), smp in zip(got, samples):
        assert sorted(members) == sorted((cv.MEMBER_JSON, cv.MEMBER_MAPS, cv.MEMBER_RGB))
        back = decode_members(members, key)
        assert back.meta.to_json() == smp.meta.to_json()
        assert members[cv.MEMBER_JSON] == smp.meta.to_json().encode()
        np.testing.assert_array_equal(back.rgb, smp.rgb)
        assert set(back.channels) == set(smp.channels)
        for c, a in smp.channels.items():
            np.testing.assert_array_equal(back.channels[c], np.asarray(a, np.float32))


def test_selection_and_member_filter(samples, shard):
    keys = [s.key for s in samples]
    assert [k for k, _ in iter_shard(shard, first=1, stride=2)] == keys[1::2]
    assert [k for k, _ in iter_shard(shard, first=4, stride=3)] == keys[4:5]
    only_json = list(iter_shard(shard, suffixes=(cv.MEMBER_JSON,)))
    assert all(list(m) == [cv.MEMBER_JSON] for _, m in only_json)
    assert all(m == {} for _, m in iter_shard(shard, suffixes=()))
    assert split_name("a/b_1.maps.exr") == ("a/b_1", "maps.exr")


def test_sample_json_bytes(samples):
    """to_json is json.dumps of the plain dict with sorted keys, compact separators, floats as repr."""
    m = samples[0].meta
    d = m.to_dict()
    assert m.to_json() == json.dumps(d, sort_keys=True, indent=None, separators=(",", ":"))
    assert d["R"] == np.asarray(m.R, np.float64).tolist() and isinstance(d["bbox_xyxy"][0], int)
    assert d["crop"]["K_map"] == m.crop.K_map.tolist() and d["crop"]["map_size"] == 128
    assert SampleMeta.from_json(m.to_json()).to_json() == m.to_json()
    assert "image_size" not in d
    with_size = dataclasses.replace(m, image_size=(480, 640))
    assert SampleMeta.from_json(with_size.to_json()).image_size == (480, 640)


def test_bad_sample_json_names_the_place(samples):
    d = samples[0].meta.to_dict()
    del d["R"]
    with pytest.raises(ShardError, match=r"^s.tar: sample k: bad sample JSON \(no field 'R'\)$"):
        SampleMeta.from_json(json.dumps(d), "s.tar: sample k")
    d = samples[0].meta.to_dict()
    d["t"] = [0.0, 1.0]
    with pytest.raises(ShardError, match=r"t has shape \(2,\), expected \(3,\)"):
        SampleMeta.from_dict(d)
    d["t"], d["class_id"] = [0.0, 0.0, 1.0], 9
    with pytest.raises(ShardError, match="class_id 9"):
        SampleMeta.from_dict(d)
    with pytest.raises(ShardError, match="bad sample JSON"):
        SampleMeta.from_json(b"{not json")
    assert issubclass(ShardError, IvfcError)


def test_bad_shards_are_one_line_errors(samples, shard, tmp_path):
    bad = tmp_path / "bad.tar"
    bad.write_bytes(b"not a tar")
    with pytest.raises(ShardError, match=r"bad\.tar: not a readable tar shard"):
        count_samples(bad)
    cut = tmp_path / "cut.tar"
    cut.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    with pytest.raises(ShardError, match=r"cut\.tar: truncated or corrupt tar shard"):
        list(iter_shard(cut))
    split = write_tar(tmp_path / "split.tar", [("a.json", b"{}"), ("b.json", b"{}"), ("a.rgb.png", b"")])
    with pytest.raises(ShardError, match=r"split\.tar: members of sample a are not consecutive"):
        list(iter_shard(split))
    twice = write_tar(tmp_path / "twice.tar", [("a.json", b"{}"), ("a.json", b"{}")])
    with pytest.raises(ShardError, match="sample a has two json members"):
        list(iter_shard(twice))
    nosuf = write_tar(tmp_path / "nosuf.tar", [("README", b"x")])
    with pytest.raises(ShardError, match="'README' is not named <key>.<suffix>"):
        list(iter_shard(nosuf))
    members = encode_sample(samples[0], half=False)
    del members[cv.MEMBER_RGB]
    with pytest.raises(ShardError, match=r"^w: missing member\(s\) rgb.png$"):
        decode_members(members, "w")
    members = dict(encode_sample(samples[0], half=False), **{cv.MEMBER_MAPS: b"garbage"})
    with pytest.raises(ShardError, match=r"^w: maps\.exr: not an OpenEXR file"):
        decode_members(members, "w")
