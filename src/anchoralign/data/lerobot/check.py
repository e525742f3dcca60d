"""Verify a LeRobot dataset end to end: `python -m anchoralign.data.lerobot.check PATH`.

Independent of the reader's decode path: every mp4 is decoded from start to end with PyAV and
its frame count compared with the parquet rows of the episodes it holds, and `meta/stats.json`
is compared with stats recomputed from the data parquet files (vectors exactly up to float
rounding; image stats are on the writer's frame subsample and only checked for shape).
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchoralign.data.lerobot import layout as L
from anchoralign.data.lerobot.writer import feature_stats


@dataclass
class CheckReport:
    root: str
    episodes: int = 0
    frames: int = 0
    video_frames: dict[str, int] = field(default_factory=dict)  # mp4 path -> decoded frames
    expected_video_frames: dict[str, int] = field(default_factory=dict)
    stats_max_abs_err: dict[str, float] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _column_array(col: pa.ChunkedArray) -> np.ndarray:
    arr = col.combine_chunks()
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type):
        return arr.flatten().to_numpy(zero_copy_only=False).reshape(len(arr), -1)
    return arr.to_numpy(zero_copy_only=False).reshape(len(arr), 1)


def check_dataset(root: str | Path, stats_atol: float = 1e-5) -> CheckReport:
    import av

    root = Path(root)
    info = L.read_info(root)
    rep = CheckReport(str(root))
    if info["codebase_version"] != "v3.0":
        rep.problems.append(f"check supports v3.0 only, got {info['codebase_version']}")
        return rep
    eps = pa.concat_tables([pq.read_table(p) for p in sorted((root / "meta/episodes").glob("*/*.parquet"))])
    rep.episodes = eps.num_rows
    data = pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet"))])
    rep.frames = data.num_rows
    if rep.frames != info["total_frames"] or rep.episodes != info["total_episodes"]:
        rep.problems.append(f"info.json says {info['total_episodes']} episodes / {info['total_frames']} frames, "
                            f"files hold {rep.episodes} / {rep.frames}")
    ep_rows = np.bincount(data.column("episode_index").to_numpy(), minlength=rep.episodes)
    lengths = eps.column("length").to_numpy()
    if not np.array_equal(ep_rows[eps.column("episode_index").to_numpy()], lengths):
        rep.problems.append("episode lengths in meta/episodes differ from the data parquet row counts")
    video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    expected: dict[str, int] = defaultdict(int)
    for key in video_keys:
        ci = eps.column(f"videos/{key}/chunk_index").to_numpy()
        fi = eps.column(f"videos/{key}/file_index").to_numpy()
        frm = eps.column(f"videos/{key}/from_timestamp").to_numpy()
        to = eps.column(f"videos/{key}/to_timestamp").to_numpy()
        for c, f, a, b, n in zip(ci, fi, frm, to, ep_rows[eps.column("episode_index").to_numpy()]):
            if abs((b - a) * info["fps"] - n) > 1e-3:
                rep.problems.append(f"{key}: from/to timestamps span {(b - a) * info['fps']:.3f} frames, parquet {n}")
            expected[info["video_path"].format(video_key=key, chunk_index=int(c), file_index=int(f))] += int(n)
    for rel, n in expected.items():
        with av.open(str(root / rel)) as c:
            got = sum(1 for _ in c.decode(c.streams.video[0]))
        rep.video_frames[rel] = got
        rep.expected_video_frames[rel] = n
        if got != n:
            rep.problems.append(f"{rel}: decodes to {got} frames, parquet has {n}")
    stats = json.loads((root / L.STATS_PATH).read_text())
    for key, feat in info["features"].items():
        if key not in stats:
            rep.problems.append(f"meta/stats.json lacks {key}")
            continue
        if feat["dtype"] == "video":
            bad = [s for s in L.STAT_NAMES if s != "count" and np.asarray(stats[key][s]).shape != (3, 1, 1)]
            if bad:
                rep.problems.append(f"meta/stats.json {key}: stats {bad} are not shaped (3, 1, 1)")
            continue
        ref = feature_stats(_column_array(data.column(key)).astype(np.float64))
        err = 0.0
        for s in L.STAT_NAMES:
            err = max(err, float(np.max(np.abs(np.asarray(stats[key][s], dtype=np.float64) - ref[s]))))
        rep.stats_max_abs_err[key] = err
        if err > stats_atol:
            rep.problems.append(f"meta/stats.json {key}: differs from recomputation by {err:.3g}")
    return rep


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m anchoralign.data.lerobot.check DATASET_ROOT")
        return 2
    rep = check_dataset(argv[0])
    print(f"{rep.root}: {rep.episodes} episodes, {rep.frames} frames")
    for rel, n in rep.video_frames.items():
        print(f"  {rel}: decoded {n} frames, parquet {rep.expected_video_frames[rel]}")
    for k, e in rep.stats_max_abs_err.items():
        print(f"  stats {k}: max |stats.json - recomputed| = {e:.2e}")
    print("OK" if rep.ok else "PROBLEMS:\n  " + "\n  ".join(rep.problems))
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
