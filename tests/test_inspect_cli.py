from drivelaw.commands.main import main

from helpers import make_clip_sample, write_shard


def test_inspect_passes_good_shards_and_prints_counts(tmp_path, capsys):
    write_shard(tmp_path / "train-handmade-000000.tar", [make_clip_sample(f"c-{i}", num_frames=9) for i in range(3)])
    assert main(["data", "inspect", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "3 good clip(s), 0 problem(s)" in out and "handmade" in out


def test_inspect_exits_non_zero_naming_each_bad_shard_and_key(tmp_path, capsys):
    good = write_shard(tmp_path / "train-handmade-000000.tar", [make_clip_sample("fine", num_frames=9)])
    bad_sample = make_clip_sample("broken", num_frames=9)
    bad_sample["mp4"] = b"not a video"
    bad = write_shard(tmp_path / "train-handmade-000001.tar", [bad_sample])
    garbage = tmp_path / "train-handmade-000002.tar"
    garbage.write_bytes(b"\x01" * 3000)
    assert main(["data", "inspect", str(good), str(bad), str(garbage)]) == 1
    out = capsys.readouterr().out
    assert f"BAD {bad} key=broken" in out
    assert f"BAD {garbage} key=-: unreadable tar" in out
    assert str(good) not in out.split("problem(s)")[1]


def test_inspect_reports_a_frame_count_mismatch(tmp_path, capsys):
    sample = make_clip_sample("short", num_frames=9)
    sample["mp4"] = make_clip_sample("other", num_frames=17)["mp4"]
    shard = write_shard(tmp_path / "x.tar", [sample])
    assert main(["data", "inspect", str(shard)]) == 1
    assert "17 frames, json says num_frames=9" in capsys.readouterr().out


def test_inspect_names_a_missing_pattern(tmp_path, capsys):
    assert main(["data", "inspect", str(tmp_path / "nope-*.tar")]) == 2
    assert "nope-*.tar" in capsys.readouterr().err
