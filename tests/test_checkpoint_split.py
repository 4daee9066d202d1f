"""tools/checkpoint_split.py: a checkpoint cut into parts joins back byte for byte and resumes;
missing, changed or foreign parts are refused with the file named."""
import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from msdc_ext.checkpoint import read_checkpoint, save_checkpoint
from msdc_ext.models import msdcnet_compact

TOOL = Path(__file__).resolve().parents[1] / "tools" / "checkpoint_split.py"
spec = importlib.util.spec_from_file_location("checkpoint_split", TOOL)
checkpoint_split = importlib.util.module_from_spec(spec)
spec.loader.exec_module(checkpoint_split)


@pytest.fixture
def checkpoint(tmp_path):
    model = msdcnet_compact(max_disp=32)
    optimizer = torch.optim.Adam(model.parameters())
    model(torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 64))[-1].mean().backward()
    optimizer.step()  # Adam's moments make it a multi-MiB file
    path = tmp_path / "run" / "checkpoint.pt"
    path.parent.mkdir()
    save_checkpoint(str(path), model, optimizer, None, 7, {"model": "compact", "max_disp": 32}, [0])
    return path


def test_split_then_join_is_byte_for_byte(checkpoint, tmp_path):
    parts = checkpoint_split.split(str(checkpoint), str(tmp_path / "state"), part_mib=1)
    assert len(parts) == -(-checkpoint.stat().st_size // 2**20) > 1
    assert all((tmp_path / "state" / name).stat().st_size <= 2**20 for name in parts)
    joined = tmp_path / "elsewhere" / "checkpoint.pt"
    checkpoint_split.join(str(tmp_path / "state"), str(joined))
    assert joined.read_bytes() == checkpoint.read_bytes() and read_checkpoint(str(joined))["step"] == 7
    # a second split into the same folder replaces the first one's parts
    fewer = checkpoint_split.split(str(checkpoint), str(tmp_path / "state"), part_mib=2)
    assert fewer == [f"part{i:03d}" for i in range(-(-checkpoint.stat().st_size // 2**21))]
    assert sorted(p.name for p in (tmp_path / "state").iterdir()) == ["manifest.json", *fewer]


def test_missing_changed_or_foreign_parts_are_refused(checkpoint, tmp_path):
    state = tmp_path / "state"
    parts = checkpoint_split.split(str(checkpoint), str(state), part_mib=1)
    with pytest.raises(FileNotFoundError, match="manifest.json is missing"):
        checkpoint_split.join(str(tmp_path), str(tmp_path / "out.pt"))
    last = state / parts[-1]
    data = last.read_bytes()
    last.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(ValueError, match="do not add up"):
        checkpoint_split.join(str(state), str(tmp_path / "out.pt"))
    last.unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(f"part {last} is missing")):
        checkpoint_split.join(str(state), str(tmp_path / "out.pt"))
    assert not (tmp_path / "out.pt").exists()  # a refused join writes nothing
    foreign = tmp_path / "notes.pt"
    foreign.write_bytes(b"not a checkpoint")
    run = subprocess.run([sys.executable, str(TOOL), "split", str(foreign), str(tmp_path / "parts")],
                         capture_output=True, text=True)
    assert run.returncode == 1 and run.stderr.startswith("checkpoint_split split: ") and str(foreign) in run.stderr
    assert json.loads((state / "manifest.json").read_text())["parts"] == parts
