"""Regenerate the committed recordings in recordings/ (replayed by the test suite).

    python tools/make_recordings.py

Each recording is a full `peghole run --force` of a config under configs/ into a scratch run
directory; its recording.mcap is copied to recordings/<name>.mcap and checked to replay
bit-identically here and within tolerance on another instruction set (the environment of
`tests/test_recordings.other_isa_env`), as it must on a machine of another CPU family.  Any
change of behaviour (a controller, a DIC parameter, the detector model, a dependency version)
makes the committed recordings diverge: that is their purpose.  After an intended change, run
this script and commit the new files.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = {"small": "configs/recording-small.yaml"}
LIMIT_BYTES = 10 * 1024 * 1024


def peghole(*args: str, env: dict | None = None) -> None:
    subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], cwd=ROOT, check=True,
                   env=env)


def other_isa_env() -> dict:
    sys.path.insert(0, str(ROOT))
    from tests.test_recordings import other_isa_env as env

    return env()


def main() -> int:
    out = ROOT / "recordings"
    out.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name, config in RECORDINGS.items():
            run_dir = Path(tmp) / name
            peghole("run", "-c", config, "--run-dir", str(run_dir), "--force")
            dest = out / f"{name}.mcap"
            shutil.copyfile(run_dir / "recording.mcap", dest)
            peghole("replay", str(dest), "--run-dir", str(Path(tmp) / f"{name}-replay"))
            peghole("replay", str(dest), "--run-dir", str(Path(tmp) / f"{name}-other-isa"),
                    env=other_isa_env())
            print(f"{dest}: {dest.stat().st_size / 1e6:.2f} MB")
    total = sum(p.stat().st_size for p in out.glob("*.mcap"))
    print(f"recordings/: {total / 1e6:.2f} MB in all")
    if total > LIMIT_BYTES:
        print("recordings/ is over 10 MB: shrink the configs", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
