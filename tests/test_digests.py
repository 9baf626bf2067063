"""pipeline.core.digests: every digest is a content digest, and each keeps the value
it had before the digests moved into one module (the values are stored in
collect.json, checkpoints, model folders and selection caches, so a change
would restart resumes and retrain kept models). The pinned values below were
computed with the functions as they were in pipeline.core.files,
pipeline.core.provenance, pipeline.collect.collection, pipeline.train.checkpoints,
pipeline.train.groups, pipeline.train.stacked.group, pipeline.train.export and
pipeline.cluster.spec."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.core.digests import (
    arrays_digest,
    config_and_code_digest,
    file_digest,
    input_digest,
    json_digest,
    name_digest,
    policy_archive_digest,
    tree_digest,
)
from pipeline.core.workspace import Workspace


def _tree(root: Path) -> Path:
    (root / "sub").mkdir(parents=True)
    (root / "a.txt").write_text("hello")
    (root / "sub" / "b.bin").write_bytes(bytes(range(256)))
    return root


def test_digests_are_content_digests(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x").write_bytes(b"1")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x").write_bytes(b"1")
    assert tree_digest(tmp_path / "a") == tree_digest(tmp_path / "b")
    (tmp_path / "b" / "x").write_bytes(b"2")
    assert tree_digest(tmp_path / "a") != tree_digest(tmp_path / "b")
    assert file_digest(tmp_path / "a" / "x") == "6b86b273ff34fce19d6b804eff5a3f5747ada4eaa22f1d49c01e52ddb7875b4b"  # sha256("1")


def test_file_and_tree_digests_keep_their_values(tmp_path: Path) -> None:
    root = _tree(tmp_path / "t")
    assert file_digest(root / "a.txt") == "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824"  # sha256
    assert file_digest(root / "a.txt", "md5") == "5d41402abc4b2a76b9719d911017c592"
    assert tree_digest(root) == "e328397df70db8769ae94b6b19619564"  # md5, as DVC
    assert tree_digest(root, "sha256") == "bfa4b7b59cdbfc77cf35f82ada4bb685617cd6443236f7d366c6aa9fd37f059c"
    assert tree_digest(root / "a.txt") == file_digest(root / "a.txt", "md5")
    # No dvc.lock under tmp_path: the content md5; a path that is not there says so.
    assert input_digest(root, root=tmp_path) == ("e328397df70db8769ae94b6b19619564", "content")
    assert input_digest(tmp_path / "nope", root=tmp_path) == ("missing", "missing")


def test_fingerprint_digests_keep_their_values(tmp_path: Path) -> None:
    rows = {"observations": np.arange(12, dtype=np.float32).reshape(3, 4), "actions": np.ones((3, 2))}
    assert arrays_digest(rows) == "27dc0b4bf4d364aa7e10b258af594a1a"
    assert arrays_digest({"actions": np.asfortranarray(rows["actions"]), **rows}) == arrays_digest(rows)  # C order
    assert json_digest({"b": [1, 2.5, "x"], "a": Path("/x")}) == "ad6c8c25a2371a552e14450b1bee751c"
    # The stacked group's fingerprint was plain json.dumps: the same bytes for JSON values.
    assert json_digest({"runs": ["a", "b"], "precision": "fp32", "device": "cpu", "compile": False}) == (
        "afeda9564e7c62d0d1e9d6e141403940"
    )
    records = [("a/data.pkl", b"xyz"), ("a/.data/serialization_id", b"123"), ("a/x", b"\0\1")]
    assert policy_archive_digest(records) == "59f6f34a45c1994622dffd29854b3c88d23f627048e12a62556d1573b6afec97"
    assert policy_archive_digest([r for r in records if "serialization_id" not in r[0]]) == policy_archive_digest(records)
    assert name_digest("x" * 200) == "94218caa"


def test_config_and_code_digest_keeps_its_value(tmp_path: Path) -> None:
    code = [tmp_path / "a.py", tmp_path / "b.json"]
    code[0].write_bytes(b"x = 1\n")
    code[1].write_bytes(b"{}")
    cfgs = [Workspace(yaw=(-0.5, 0.5)), {"n": None, "k": 2}, "soft"]
    assert config_and_code_digest(cfgs, code) == "a0c14be1fc685700"
    code[0].write_bytes(b"x = 2\n")
    assert config_and_code_digest(cfgs, code) != "a0c14be1fc685700"  # the code is part of it
