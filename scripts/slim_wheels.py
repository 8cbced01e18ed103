"""Repack the device wheels in .whl/ without the parts a device run never imports.

A device call carries the working tree and `.whl/` together under 64 MiB; mujoco's wheel alone
holds 15 MB of the `experimental/studio` GUI, mujoco-mjx 6 MB of test models, pandas 3 MB of its
tests. Dropped members are named by prefix below; RECORD keeps listing them (pip does not check
it on install). Run after `bash ../shared/gpu/wheels.sh ...`:  python3 scripts/slim_wheels.py
"""
import pathlib
import zipfile

DROP = ("mujoco/experimental/", "mujoco/mjx/test_data/barkour", "mujoco/mjx/test_data/shadow_hand",
        "pandas/tests/")

for wheel in sorted(pathlib.Path(".whl").glob("*.whl")):
    with zipfile.ZipFile(wheel) as src:
        members = src.infolist()
        keep = [m for m in members if not m.filename.startswith(DROP)]
        if len(keep) == len(members):
            continue
        tmp = wheel.with_suffix(".tmp")
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
            for m in keep:
                dst.writestr(m, src.read(m))
    before = wheel.stat().st_size
    tmp.replace(wheel)
    print(f"{wheel.name}: {before / 1e6:.1f} -> {wheel.stat().st_size / 1e6:.1f} MB")
