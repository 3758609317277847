"""The loopback Hub server, driven by the real huggingface_hub client and LeRobot's own loaders."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from helpers import tiny_dataset
from hub_server import LoopbackEscapeError, LoopbackHub, git_blob_sha, hub_server  # noqa: F401

REPO = "prefpi/rollouts"
EXTRA = ("prefpi/iteration", "prefpi/score", "prefpi/preferred")


def _dataset_with_extras(root, *, n_episodes: int, seed: int, iteration: int):
    """A tiny v3 dataset whose meta/episodes parquet carries extra per-episode columns."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tiny_dataset(root, n_episodes=n_episodes, episode_len=6, repo_id=REPO, seed=seed)
    (path,) = (root / "meta" / "episodes").rglob("*.parquet")
    table = pq.read_table(path)
    n = table.num_rows
    table = table.append_column(EXTRA[0], pa.array([iteration] * n, pa.int64()))
    table = table.append_column(EXTRA[1], pa.array([iteration + i / 10 for i in range(n)], pa.float64()))
    table = table.append_column(EXTRA[2], pa.array([i % 2 == 0 for i in range(n)]))
    pq.write_table(table, path)


def _episode_extras(ds) -> dict:
    eps = ds.meta.episodes
    return {k: list(eps[k]) for k in EXTRA}


def test_dataset_push_to_branches_tag_and_read_back(hub_server, tmp_path):
    from huggingface_hub import HfApi
    from huggingface_hub.errors import RevisionNotFoundError
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _dataset_with_extras(tmp_path / "it0", n_episodes=4, seed=0, iteration=0)
    _dataset_with_extras(tmp_path / "it1", n_episodes=3, seed=1, iteration=1)
    src0 = LeRobotDataset(REPO, root=tmp_path / "it0")
    src1 = LeRobotDataset(REPO, root=tmp_path / "it1")
    assert src0.revision == "v3.0"  # a dataset loaded from disk keeps LeRobot's codebase version as revision

    # On a fresh repo, push_to_hub(branch=...) asks create_branch to start from that revision ("v3.0"),
    # which does not exist yet: the Hub (and this server) refuse. A dataset from LeRobotDataset.create()
    # has revision None and branches from main; so does one whose revision is reset.
    with pytest.raises(RevisionNotFoundError):
        src0.push_to_hub(branch="iter_000")
    src0.revision = None
    src0.push_to_hub(branch="iter_000")
    # Now the v3.0 tag exists (tag_version=True) and points at iter_000: the next branch forks from it.
    src1.push_to_hub(branch="iter_001")

    refs = hub_server.refs(REPO, "dataset")
    assert set(refs["branches"]) == {"main", "iter_000", "iter_001"}
    assert refs["tags"] == {"v3.0": refs["branches"]["iter_001"]}
    api_refs = HfApi().list_repo_refs(REPO, repo_type="dataset")
    assert {b.name: b.target_commit for b in api_refs.branches} == refs["branches"]
    assert hub_server.files(REPO, "main", "dataset").keys() == {".gitattributes"}
    for branch, src in (("iter_000", tmp_path / "it0"), ("iter_001", tmp_path / "it1")):
        remote = hub_server.files(REPO, branch, "dataset")
        assert "README.md" in remote  # the dataset card went to the branch too
        for path in src.rglob("*"):
            if path.is_file() and ".cache" not in path.parts:
                assert remote[path.relative_to(src).as_posix()] == path.read_bytes(), path
    hist1 = [c.sha for c in hub_server.history(REPO, "iter_001", "dataset")]
    assert refs["branches"]["iter_000"] in hist1

    # Read back with LeRobot's own loader into fresh, empty roots.
    back0 = LeRobotDataset(REPO, root=tmp_path / "dl0", revision="iter_000")
    back1 = LeRobotDataset(REPO, root=tmp_path / "dl1", revision="iter_001")
    for back, src in ((back0, src0), (back1, src1)):
        assert (back.num_episodes, back.num_frames) == (src.num_episodes, src.num_frames)
        assert _episode_extras(back) == _episode_extras(src)
        for i in (0, src.num_frames - 1):
            a, b = back[i], src[i]
            for key in ("observation.state", "observation.environment_state", "action", "episode_index"):
                np.testing.assert_array_equal(a[key].numpy(), b[key].numpy())
            assert a["task"] == b["task"]
    assert _episode_extras(back0)["prefpi/iteration"] == [0] * 4
    assert _episode_extras(back1)["prefpi/score"] == pytest.approx([1.0, 1.1, 1.2])

    # No revision: LeRobot resolves its codebase version through list_repo_refs -> tag v3.0 -> iter_001.
    by_tag = LeRobotDataset(REPO, root=tmp_path / "dl_tag")
    assert by_tag.revision == "v3.0" and by_tag.num_episodes == 3
    # A subset of episodes downloads only the files it needs, and filters the metadata.
    subset = LeRobotDataset(REPO, root=tmp_path / "dl_sub", revision="iter_000", episodes=[1, 3])
    assert subset.num_frames == 12 and sorted(set(int(e) for e in subset.hf_dataset["episode_index"])) == [1, 3]
    assert ("POST", "/api/validate-yaml") in {(m, p) for m, p, _ in hub_server.requests}  # card check, rerouted
    assert not hub_server.unrouted


def test_model_checkpoint_upload_folder_and_snapshot_download(hub_server, tmp_path):
    from huggingface_hub import HfApi, hf_hub_download, snapshot_download
    from huggingface_hub.errors import HfHubHTTPError

    ckpt = tmp_path / "pretrained_model"
    (ckpt / "processors").mkdir(parents=True)
    files = {
        "config.json": json.dumps({"type": "prefpi", "horizon": 8}).encode(),
        "model.safetensors": np.random.default_rng(0).bytes(50_000),
        "train_config.json": b"{}",
        "processors/policy_preprocessor.json": b'{"steps": []}',
        "empty.txt": b"",
    }
    for name, data in files.items():
        (ckpt / name).write_bytes(data)

    api = HfApi()
    url = api.create_repo("prefpi/policy", repo_type="model")
    assert url.repo_id == "prefpi/policy" and url.endpoint == hub_server.endpoint
    with pytest.raises(HfHubHTTPError) as err:
        api.create_repo("prefpi/policy", repo_type="model")
    assert err.value.response.status_code == 409
    api.create_repo("prefpi/policy", repo_type="model", exist_ok=True)

    c1 = api.upload_folder(repo_id="prefpi/policy", folder_path=ckpt, repo_type="model", commit_message="iter 0")
    assert len(c1.oid) == 40 and c1.repo_url.repo_id == "prefpi/policy"
    info = api.model_info("prefpi/policy", files_metadata=True)
    assert info.sha == c1.oid
    sizes = {s.rfilename: s.size for s in info.siblings}
    assert sizes == {".gitattributes": sizes[".gitattributes"], **{k: len(v) for k, v in files.items()}}
    assert {s.rfilename: s.blob_id for s in info.siblings}["config.json"] == git_blob_sha(files["config.json"])

    snap = snapshot_download("prefpi/policy", cache_dir=tmp_path / "cache")
    assert os.path.basename(snap) == c1.oid
    for name, data in files.items():
        assert open(os.path.join(snap, name), "rb").read() == data
    local = snapshot_download("prefpi/policy", local_dir=tmp_path / "local")
    assert (tmp_path / "local" / "model.safetensors").read_bytes() == files["model.safetensors"]
    assert os.path.samefile(local, tmp_path / "local")

    # Re-uploading unchanged files makes no commit (the client compares git oids from preupload).
    n_commits = len(hub_server.history("prefpi/policy"))
    assert api.upload_folder(repo_id="prefpi/policy", folder_path=ckpt).oid == c1.oid
    assert len(hub_server.history("prefpi/policy")) == n_commits
    # A change makes a new commit; the old revision stays readable (copy-on-write snapshots).
    (ckpt / "model.safetensors").write_bytes(b"new weights")
    c2 = api.upload_folder(repo_id="prefpi/policy", folder_path=ckpt, commit_message="iter 1")
    assert c2.oid != c1.oid
    commit_bodies = [p for m, p, s in hub_server.requests if "/commit/" in p and m == "POST"]
    assert len(commit_bodies) == 2
    new = hf_hub_download("prefpi/policy", "model.safetensors", cache_dir=tmp_path / "cache")
    old = hf_hub_download("prefpi/policy", "model.safetensors", revision=c1.oid, cache_dir=tmp_path / "cache")
    assert open(new, "rb").read() == b"new weights" and open(old, "rb").read() == files["model.safetensors"]
    assert [c.title for c in api.list_repo_commits("prefpi/policy")] == ["iter 1", "iter 0", "initial commit"]
    assert not hub_server.unrouted


def test_upload_folder_with_xet_enabled_still_travels_inline(hub_server, tmp_path, monkeypatch):
    """If HF_HUB_DISABLE_XET is forgotten, upload_folder takes the xet pipeline, which still commits inline."""
    from huggingface_hub import HfApi, constants, snapshot_download

    monkeypatch.setattr(constants, "HF_HUB_DISABLE_XET", False)
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "model.safetensors").write_bytes(b"\0" * 40_000)
    HfApi().create_repo("prefpi/xet")
    HfApi().upload_folder(repo_id="prefpi/xet", folder_path=tmp_path / "ckpt")
    snap = snapshot_download("prefpi/xet", local_dir=tmp_path / "dl")
    assert open(os.path.join(snap, "model.safetensors"), "rb").read() == b"\0" * 40_000
    assert [p for _, p, _ in hub_server.requests if "/commit/" in p] == ["/api/models/prefpi/xet/commit/main"]
    assert not hub_server.unrouted


def test_hub_semantics_errors_and_listing(tmp_path):
    from huggingface_hub import CommitOperationAdd, CommitOperationDelete, HfApi
    from huggingface_hub.errors import (
        EntryNotFoundError,
        HfHubHTTPError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    with LoopbackHub(tree_page_size=3) as hub, hub.patch_client(cache_dir=tmp_path):
        api = HfApi()
        assert api.whoami()["name"] == hub.username
        with pytest.raises(RepositoryNotFoundError):
            api.repo_info("nobody/nothing", repo_type="dataset")
        api.create_repo("me/data", repo_type="dataset", private=True)
        ops = [CommitOperationAdd(f"d/{i}/f{j}.txt", f"{i}-{j}".encode()) for i in range(3) for j in range(2)]
        ops.append(CommitOperationAdd("top.txt", b"top"))
        c = api.create_commit("me/data", ops, commit_message="files", repo_type="dataset")
        # Tree listing: recursive (paginated by 3 here) and one level.
        rec = list(api.list_repo_tree("me/data", repo_type="dataset", recursive=True))
        assert sorted(e.path for e in rec) == sorted(
            [".gitattributes", "top.txt", "d", "d/0", "d/1", "d/2"] + [op.path_in_repo for op in ops[:-1]])
        assert sum(1 for m, p, s in hub.requests if "/tree/" in p) == 4  # 12 entries, 3 per page
        assert sorted(e.path for e in api.list_repo_tree("me/data", "d", repo_type="dataset")) == ["d/0", "d/1", "d/2"]
        assert sorted(api.list_repo_files("me/data", repo_type="dataset")) == sorted(
            [".gitattributes", "top.txt"] + [op.path_in_repo for op in ops[:-1]])
        with pytest.raises(EntryNotFoundError):
            list(api.list_repo_tree("me/data", "nope", repo_type="dataset"))
        # Refs: branches, tags, their errors.
        with pytest.raises(RevisionNotFoundError):
            api.create_branch("me/data", branch="b", revision="v9.9", repo_type="dataset")
        api.create_branch("me/data", branch="b", repo_type="dataset")
        with pytest.raises(HfHubHTTPError) as err:
            api.create_branch("me/data", branch="b", repo_type="dataset")
        assert err.value.response.status_code == 409
        api.create_branch("me/data", branch="b", repo_type="dataset", exist_ok=True)
        api.create_tag("me/data", tag="v1", revision="b", repo_type="dataset")
        with pytest.raises(HfHubHTTPError):
            api.create_tag("me/data", tag="v1", repo_type="dataset")
        api.create_tag("me/data", tag="v1", repo_type="dataset", exist_ok=True)
        with pytest.raises(RevisionNotFoundError):
            api.delete_tag("me/data", tag="nope", repo_type="dataset")
        with pytest.raises(RevisionNotFoundError):  # commits go to existing branches only, like the Hub
            api.upload_file(path_or_fileobj=b"x", path_in_repo="x", repo_id="me/data", repo_type="dataset",
                            revision="no-such-branch")
        with pytest.raises(HfHubHTTPError) as err:
            api.upload_file(path_or_fileobj=b"x", path_in_repo="x", repo_id="me/data", repo_type="dataset",
                            revision="v1")
        assert err.value.response.status_code == 400
        c2 = api.create_commit("me/data", [CommitOperationDelete("d/"), CommitOperationAdd("new.txt", b"n")],
                               commit_message="prune", repo_type="dataset", revision="b", parent_commit=c.oid)
        assert api.list_repo_files("me/data", repo_type="dataset", revision="b") == [".gitattributes", "new.txt",
                                                                                     "top.txt"]
        assert hub.refs("me/data", "dataset") == {"branches": {"main": c.oid, "b": c2.oid}, "tags": {"v1": c.oid}}
        with pytest.raises(HfHubHTTPError) as err:  # parent_commit no longer the head
            api.create_commit("me/data", [CommitOperationAdd("z", b"z")], commit_message="stale",
                              repo_type="dataset", revision="b", parent_commit=c.oid)
        assert err.value.response.status_code == 412
        with pytest.raises(EntryNotFoundError):
            api.create_commit("me/data", [CommitOperationDelete("missing.txt")], commit_message="rm",
                              repo_type="dataset")
        assert api.file_exists("me/data", "top.txt", repo_type="dataset")
        assert not api.file_exists("me/data", "new.txt", repo_type="dataset")
        assert api.revision_exists("me/data", "v1", repo_type="dataset")
        assert not api.revision_exists("me/data", "v2", repo_type="dataset")
        api.delete_branch("me/data", branch="b", repo_type="dataset")
        assert [b.name for b in api.list_repo_refs("me/data", repo_type="dataset").branches] == ["main"]
        # Auth: writes need the token; a private repo is invisible to anonymous and wrong-token readers.
        with pytest.raises(HfHubHTTPError) as err:
            HfApi(token="wrong").create_repo("me/other")
        assert err.value.response.status_code == 401
        with pytest.raises(RepositoryNotFoundError):
            HfApi(token=False).repo_info("me/data", repo_type="dataset")
        # Range requests (used to resume downloads).
        from huggingface_hub.utils import get_session

        r = get_session().get(f"{hub.endpoint}/datasets/me/data/resolve/main/top.txt",
                              headers={"Range": "bytes=1-", "authorization": f"Bearer {hub.token}"})
        assert (r.status_code, r.content, r.headers["X-Repo-Commit"]) == (206, b"op", c.oid)
        # Nothing may leave the loopback address.
        with pytest.raises(LoopbackEscapeError):
            get_session().get("https://huggingface.co/api/whoami-v2")
        assert not hub.errors


def test_subprocess_client_uses_env_only(hub_server, tmp_path):
    """A fresh interpreter pointed at the server by its environment (plus the generated sitecustomize guard)."""
    script = textwrap.dedent(r"""
        import sys
        from huggingface_hub import DatasetCard, HfApi, constants, get_session, hf_hub_download
        assert constants.ENDPOINT == sys.argv[1] and not constants.HF_HUB_OFFLINE
        api = HfApi()
        api.create_repo("sub/proc", repo_type="dataset", exist_ok=True)
        api.upload_file(path_or_fileobj=b"hello", path_in_repo="a/b.txt", repo_id="sub/proc", repo_type="dataset")
        DatasetCard("---\nlicense: mit\n---\n# card\n").push_to_hub("sub/proc", repo_type="dataset")
        try:
            get_session().get("https://example.com/")
            raise SystemExit("escaped the loopback hub")
        except RuntimeError as e:
            assert "blocked request" in str(e)
        print(open(hf_hub_download("sub/proc", "a/b.txt", repo_type="dataset"), "rb").read().decode())
    """)
    base = {k: v for k, v in os.environ.items() if not k.startswith("HF_")}
    env = hub_server.subprocess_env(base, hf_home=tmp_path / "hf_home")
    proc = subprocess.run([sys.executable, "-c", script, hub_server.endpoint], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip() == "hello"
    remote = hub_server.files("sub/proc", repo_type="dataset")
    assert remote["a/b.txt"] == b"hello" and remote["README.md"].startswith(b"---\nlicense: mit")
    assert (tmp_path / "hf_home" / "hub").is_dir()  # its cache went to the given HF_HOME
