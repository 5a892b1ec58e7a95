#!/usr/bin/env python3
"""LeRobot v3.0 dataset layout, with pyarrow only (no lerobot, datasets or numpy install).

    layout.py check DIR          checks DIR as LeRobot 0.6 (codebase_version v3.0) reads it:
                                 meta/info.json fields, meta/tasks.parquet (pandas index
                                 `task`), meta/episodes/*/*.parquet (frame ranges), the data
                                 files of data_path (one column per non-video feature, the
                                 declared dtypes and shapes, images as the Hugging Face Image
                                 struct {bytes, path} with embedded bytes, frame/episode indices)
    layout.py write-fixture DIR  writes the tiny dataset crates/gvla-data/tests/fixtures/lerobot-v3
                                 is: as LeRobot's writer lays it out (float32 state and action,
                                 snappy, no gvla.* columns), 2 episodes of 3 and 2 frames, 8x6 PNGs

The layout followed: huggingface/lerobot at 7427f318 (0.6.2), src/lerobot/datasets/utils.py
(INFO_PATH, DEFAULT_DATA_PATH, DEFAULT_EPISODES_PATH, DEFAULT_TASKS_PATH), feature_utils.py
(get_hf_features_from_features), dataset_writer.py and dataset_metadata.py (episode columns).
"""

import json
import struct
import sys
import zlib
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

SCALARS = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(),
           "string": pa.string(), "bool": pa.bool_()}
EPISODE_COLUMNS = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                   "dataset_from_index", "dataset_to_index"]
DEFAULT_FEATURES = ["timestamp", "frame_index", "episode_index", "index", "task_index"]


def fail(path, message):
    sys.exit(f"{path}: {message}")


def check(root: Path):
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    for key in ["codebase_version", "fps", "features", "total_episodes", "total_frames",
                "chunks_size", "data_path"]:
        if key not in info:
            fail(info_path, f"missing `{key}`")
    if info["codebase_version"] != "v3.0":
        fail(info_path, f"codebase_version {info['codebase_version']!r}, expected 'v3.0'")
    features = info["features"]
    for key in DEFAULT_FEATURES:
        if key not in features:
            fail(info_path, f"features lack the default `{key}`")
    for key, ft in features.items():
        if not {"dtype", "shape", "names"} <= set(ft):
            fail(info_path, f"feature `{key}` needs dtype, shape and names")

    tasks_path = root / "meta/tasks.parquet"
    tasks = pq.read_table(tasks_path)
    pandas = json.loads(tasks.schema.metadata[b"pandas"])
    if pandas["index_columns"] != ["task"] or tasks.column_names != ["task_index", "task"]:
        fail(tasks_path, f"expected column task_index and index task, got {tasks.column_names}")
    if tasks.num_rows != info.get("total_tasks", tasks.num_rows):
        fail(tasks_path, f"{tasks.num_rows} tasks, info.json says {info['total_tasks']}")

    episodes = pa.concat_tables(
        pq.read_table(p) for p in sorted((root / "meta/episodes").glob("*/*.parquet")))
    for c in EPISODE_COLUMNS:
        if c not in episodes.column_names:
            fail(root / "meta/episodes", f"missing column `{c}`")
    eps = episodes.to_pylist()
    if len(eps) != info["total_episodes"]:
        fail(root / "meta/episodes", f"{len(eps)} episodes, info.json says {info['total_episodes']}")
    next_frame = 0
    for e in eps:
        if e["dataset_from_index"] != next_frame or \
           e["dataset_to_index"] - e["dataset_from_index"] != e["length"]:
            fail(root / "meta/episodes", f"episode {e['episode_index']}: bad frame range")
        next_frame = e["dataset_to_index"]

    files = []
    for e in eps:
        f = root / info["data_path"].format(chunk_index=e["data/chunk_index"],
                                            file_index=e["data/file_index"])
        if f not in files:
            files.append(f)
    frames = 0
    for f in files:
        table = pq.read_table(f)
        for key, ft in features.items():
            if ft["dtype"] == "video":
                continue
            if key not in table.column_names:
                fail(f, f"missing column `{key}` of feature `{key}`")
            check_column(f, key, ft, table.column(key))
        frames += table.num_rows
    if frames != info["total_frames"]:
        fail(info_path, f"total_frames {info['total_frames']}, data files hold {frames}")
    print(f"{root}: LeRobot v3.0 layout ok ({len(eps)} episodes, {frames} frames, "
          f"{len(files)} data file(s))")


def check_column(path, key, ft, col):
    t = col.type
    if ft["dtype"] == "image":
        if not (pa.types.is_struct(t) and {t.field(i).name for i in range(t.num_fields)}
                == {"bytes", "path"}):
            fail(path, f"column `{key}`: {t}, expected the Image struct {{bytes, path}}")
        if any(v["bytes"] is None for v in col.to_pylist()):
            fail(path, f"column `{key}`: an image without embedded bytes")
        return
    want = SCALARS.get(ft["dtype"])
    if want is None:
        fail(path, f"column `{key}`: dtype {ft['dtype']} not checked here")
    shape = ft["shape"]
    if shape == [1]:
        if t != want:
            fail(path, f"column `{key}`: {t}, expected {want}")
    elif len(shape) == 1:
        if not (pa.types.is_fixed_size_list(t) or pa.types.is_list(t)) or t.value_type != want:
            fail(path, f"column `{key}`: {t}, expected a list of {want}")
        if any(len(v) != shape[0] for v in col.to_pylist()):
            fail(path, f"column `{key}`: a row is not of length {shape[0]}")


def png(width, height, rgb):
    raw = b"".join(b"\x00" + bytes(rgb) * width for _ in range(height))
    chunk = lambda kind, data: (struct.pack(">I", len(data)) + kind + data
                                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def write_fixture(root: Path):
    lengths, fps, state_dim, action_dim = [3, 2], 2, 9, 12
    rows = {k: [] for k in ["observation.images.front", "observation.state", "action",
                            "timestamp", "frame_index", "episode_index", "index", "task_index"]}
    index = 0
    for ep, n in enumerate(lengths):
        for f in range(n):
            rows["observation.images.front"].append(
                {"bytes": png(8, 6, (40 * index, 200, 90)), "path": f"frame-{f:06d}.png"})
            rows["observation.state"].append([0.5 * (index + k) for k in range(state_dim)])
            rows["action"].append([0.25 * (index - k) for k in range(action_dim)])
            rows["timestamp"].append(f / fps)
            rows["frame_index"].append(f)
            rows["episode_index"].append(ep)
            rows["index"].append(index)
            rows["task_index"].append(0)
            index += 1
    image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    data = pa.table({
        "observation.images.front": pa.array(rows["observation.images.front"], image),
        "observation.state": pa.array(rows["observation.state"], pa.list_(pa.float32(), state_dim)),
        "action": pa.array(rows["action"], pa.list_(pa.float32(), action_dim)),
        "timestamp": pa.array(rows["timestamp"], pa.float32()),
        **{k: pa.array(rows[k], pa.int64()) for k in DEFAULT_FEATURES[1:]},
    })
    (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(data, root / "data/chunk-000/file-000.parquet", compression="snappy")
    starts = [sum(lengths[:i]) for i in range(len(lengths))]
    episodes = pa.table({
        "episode_index": pa.array(range(len(lengths)), pa.int64()),
        "tasks": pa.array([["pick the cube"]] * len(lengths), pa.list_(pa.string())),
        "length": pa.array(lengths, pa.int64()),
        "data/chunk_index": pa.array([0] * len(lengths), pa.int64()),
        "data/file_index": pa.array([0] * len(lengths), pa.int64()),
        "dataset_from_index": pa.array(starts, pa.int64()),
        "dataset_to_index": pa.array([s + n for s, n in zip(starts, lengths)], pa.int64()),
        "meta/episodes/chunk_index": pa.array([0] * len(lengths), pa.int64()),
        "meta/episodes/file_index": pa.array([0] * len(lengths), pa.int64()),
    })
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(episodes, root / "meta/episodes/chunk-000/file-000.parquet")
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
         "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode",
         "numpy_type": "object", "metadata": None}]}
    tasks = pa.table({"task_index": pa.array([0], pa.int64()),
                      "task": pa.array(["pick the cube"])})
    tasks = tasks.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(tasks, root / "meta/tasks.parquet")
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0", "robot_type": "so101_follower",
        "total_episodes": len(lengths), "total_frames": index, "total_tasks": 1,
        "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
        "fps": fps, "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": {
            "observation.images.front": {"dtype": "image", "shape": [6, 8, 3],
                                         "names": ["height", "width", "channels"]},
            "observation.state": {"dtype": "float32", "shape": [state_dim],
                                  "names": [f"joint_{k}" for k in range(state_dim)]},
            "action": {"dtype": "float32", "shape": [action_dim],
                       "names": [f"joint_{k}" for k in range(action_dim)]},
            "timestamp": scalar("float32"),
            **{k: scalar("int64") for k in DEFAULT_FEATURES[1:]},
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4) + "\n")
    print(f"wrote {root}")


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in ("check", "write-fixture"):
        sys.exit(__doc__)
    (check if sys.argv[1] == "check" else write_fixture)(Path(sys.argv[2]))
