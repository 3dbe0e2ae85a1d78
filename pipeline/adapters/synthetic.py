"""Adapter for the embedded synthetic world written by the ``render-world`` stage (``pipeline.stages.render``; the layout: ``cache_schema.synthetic``)."""

from __future__ import annotations

import json
from pathlib import Path

from cache_schema.errors import ValidationError
from cache_schema.manifest import FrameRecord
from cache_schema.synthetic import META, SPLIT_RECORD, frame_name
from pipeline.adapters.base import AdapterResult, DatasetAdapter


class SyntheticAdapter(DatasetAdapter):
    """Reads ``<root>/<split>/_split.json`` and each sequence's ``meta.json``; images stay where they are."""

    name = "synthetic"
    version = "1"

    def splits(self) -> list[str]:
        return sorted(p.parent.name for p in self.root.glob(f"*/{SPLIT_RECORD}"))

    def _split_record(self, split: str) -> dict:
        path = self.root / split / SPLIT_RECORD
        if not path.is_file():
            raise ValidationError(str(path), "split is missing or not completely rendered (no split record)")
        return self._read_json(path)

    @staticmethod
    def _read_json(path: Path) -> dict:
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise ValidationError(str(path), "file does not exist") from None
        except json.JSONDecodeError as e:
            raise ValidationError(str(path), f"invalid JSON ({e})") from None

    def input_files(self, split: str) -> list[Path]:
        rec = self._split_record(split)
        files = [self.root / split / SPLIT_RECORD]
        for seq in rec["sequences"]:
            seq_dir = self.root / split / seq
            files.append(seq_dir / META)
            for sub in ("rgb", "depth", "motion", "instance"):
                files.extend(sorted((seq_dir / sub).glob("*.png")))
        return files

    def scan(self, split: str) -> AdapterResult:
        rec = self._split_record(split)
        out = AdapterResult()
        for seq in rec["sequences"]:
            meta_path = self.root / split / seq / META
            meta = self._read_json(meta_path)
            if meta.get("split_hash") != rec["split_hash"]:
                raise ValidationError(str(meta_path), "sequence was rendered with other settings than its split")
            k = meta["intrinsics"]
            ts, poses = meta["timestamps_ns"], meta["cam_to_world"]
            if len(ts) != len(poses):
                raise ValidationError(str(meta_path), f"{len(ts)} timestamps but {len(poses)} poses")
            for i, (t, c2w) in enumerate(zip(ts, poses)):
                rel = f"{split}/{seq}"
                name = frame_name(i)
                out.records.append(
                    FrameRecord(
                        dataset=self.name,
                        split=split,
                        sequence_id=seq,
                        frame_index=i,
                        timestamp_ns=int(t),
                        image_path=f"{rel}/rgb/{name}",
                        width=int(meta["width"]),
                        height=int(meta["height"]),
                        fx=float(k["fx"]),
                        fy=float(k["fy"]),
                        cx=float(k["cx"]),
                        cy=float(k["cy"]),
                        cam_to_world=c2w,
                        depth_path=f"{rel}/depth/{name}",
                        depth_kind="dense",
                        motion_mask_path=f"{rel}/motion/{name}",
                        instance_path=f"{rel}/instance/{name}",
                        extras={
                            "behaviour": meta["behaviour"],
                            "style": meta["style"],
                            "static_camera": meta["behaviour"] == "static",
                            "ego_speed_mps": meta["ego_speed_mps"][i],
                        },
                    )
                )
        return out
