"""Moves a training run between machines that pass files only up to a size (a job system's
artifact limit, an upload cap): `split` cuts a checkpoint's bytes into numbered parts, `join`
puts them back together byte for byte, so the joined file resumes the run exactly as the
original would. `split` checks that the checkpoint loads before cutting it (and removes the parts
of an earlier split in the folder); `join` checks the size and SHA-256 recorded in the manifest.

    python tools/checkpoint_split.py split runs/paper/checkpoint.pt OUT/state --part-mib 15
    python tools/checkpoint_split.py join OUT/state runs/paper/checkpoint.pt
"""
import argparse
import hashlib
import json
import os
import sys

from msdc_ext.arguments import POSITIVE_INT
from msdc_ext.checkpoint import read_checkpoint
from msdc_ext.data.io import write_atomically

MANIFEST = "manifest.json"


def split(checkpoint, folder, part_mib=15):
    read_checkpoint(checkpoint)  # a file that would not resume is not worth moving
    with open(checkpoint, "rb") as f:
        data = f.read()
    size = part_mib * 2**20
    os.makedirs(folder, exist_ok=True)
    for stale in os.listdir(folder):
        if stale.startswith("part") or stale == MANIFEST:
            os.remove(os.path.join(folder, stale))
    parts = []
    for index, start in enumerate(range(0, len(data), size)):
        name = f"part{index:03d}"
        with open(os.path.join(folder, name), "wb") as f:
            f.write(data[start: start + size])
        parts.append(name)
    with open(os.path.join(folder, MANIFEST), "w") as f:
        json.dump({"parts": parts, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}, f)
    return parts


def join(folder, checkpoint):
    manifest_path = os.path.join(folder, MANIFEST)
    if not os.path.isfile(manifest_path):
        raise FileNotFoundError(f"{manifest_path} is missing: not a folder written by `split`")
    with open(manifest_path) as f:
        manifest = json.load(f)
    data = b""
    for name in manifest["parts"]:
        path = os.path.join(folder, name)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"part {path} is missing")
        with open(path, "rb") as f:
            data += f.read()
    if len(data) != manifest["bytes"] or hashlib.sha256(data).hexdigest() != manifest["sha256"]:
        raise ValueError(f"the parts in {folder} do not add up to the checkpoint that was split "
                         f"({len(data)} of {manifest['bytes']} bytes, or a different checksum)")
    os.makedirs(os.path.dirname(checkpoint) or ".", exist_ok=True)

    def write(temporary):
        with open(temporary, "wb") as f:
            f.write(data)

    write_atomically(checkpoint, write)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="action", required=True)
    cut = commands.add_parser("split", help="checkpoint -> folder of parts")
    cut.add_argument("checkpoint")
    cut.add_argument("folder")
    cut.add_argument("--part-mib", type=POSITIVE_INT, default=15, help="largest part, MiB (default: 15)")
    glue = commands.add_parser("join", help="folder of parts -> checkpoint")
    glue.add_argument("folder")
    glue.add_argument("checkpoint")
    args = parser.parse_args()
    try:
        if args.action == "split":
            print(f"{len(split(args.checkpoint, args.folder, args.part_mib))} parts in {args.folder}")
        else:
            join(args.folder, args.checkpoint)
            print(f"wrote {args.checkpoint}")
    except (OSError, ValueError) as error:
        sys.exit(f"checkpoint_split {args.action}: {error}")


if __name__ == "__main__":
    main()
