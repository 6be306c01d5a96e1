#!/usr/bin/env bash
# Fetches into .whl1/ the cp312 manylinux wheels of what the GPU path loads and the GPU image lacks,
# so that a device command that carries .whl1 installs them without a package registry.
#
#   bash scripts/gpu_wheels.sh              # measure, fetch, print the folder's size
#   bash scripts/gpu_wheels.sh --list       # only print what would be fetched
#   IMPORT_LOG=log.jsonl bash scripts/gpu_wheels.sh   # also what a traced run recorded
#   bash scripts/gpu_wheels.sh --trim WHEEL...        # only repack WHEELs in place (see trim)
#
# The set is measured: scripts/gpu_imports.py imports the GPU entry points and attributes every
# loaded module to its distribution; what scripts/gpu_image_packages.txt (the image's pip list)
# names and the CUDA stack (jax, jaxlib, numpy, scipy, ...) are left to the image. mujoco is
# pinned to the version mujoco-mjx was built for, and the runtime requirements that mujoco wheel
# declares are fetched too when the image lacks them. The command carries at most 64 MiB with
# every tracked file, so the script fails if .whl1/ and the tracked tree do not fit in LIMIT.
# After fetching, it repacks the wheels without what the GPU path never loads (trim: mujoco's
# Studio viewer, headers, test data and tests, the Filament renderer) and writes
# scripts/gpu_wheels.manifest (each wheel's bytes and their total), which tests/test_gpu_carry.py
# adds to the tracked files' size.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
LIMIT=${LIMIT:-$((64 * 1024 * 1024))}
DEST=.whl1
MANIFEST=scripts/gpu_wheels.manifest

# trim WHEEL...: repacks each wheel in place, same file name, without the paths DROP matches (a
# glob's * also matches /); its *.dist-info/RECORD loses their rows, the kept files keep their
# bytes, hashes and dates, so the result is reproducible and pip installs it as before. What stays
# is what `import mujoco` loads (the bindings, libmujoco, every library in mujoco/plugin/, the
# classic GL renderer) and all of mujoco.mjx (its warp back end included). Wheels DROP does not
# touch are left as they are.
trim() {
  "$PY" - "$@" <<'PYEOF'
import csv, fnmatch, io, os, re, sys, zipfile

DROP = (
    ("mujoco/experimental/*", "MuJoCo Studio (web viewer), Dear ImGui and ImPlot bindings"),
    ("mujoco/include/*", "C headers, for building against libmujoco"),
    ("mujoco/testdata/*", "test data"),
    ("mujoco/mjx/test_data/*", "test data"),
    ("mujoco/mjx/integration_test/*", "tests"),
    ("mujoco/sysid/tests/*", "tests"),
    ("mujoco/*_test.py", "tests"),
    ("mujoco/_render_filament.*", "Filament renderer (mujoco.mjrf)"),
    ("mujoco/mjrf.py", "Filament renderer"),
    ("mujoco/rendering/filament/*", "Filament renderer"),
)

for path in sys.argv[1:]:
    with zipfile.ZipFile(path) as z:
        infos = z.infolist()
        drop = {i.filename for i in infos if any(fnmatch.fnmatchcase(i.filename, g) for g, _ in DROP)}
        if not drop:
            continue
        record = [i.filename for i in infos if re.fullmatch(r"[^/]+\.dist-info/RECORD", i.filename)]
        assert len(record) == 1, (path, record)
        kept = {i.filename for i in infos if not i.filename.endswith("/")} - drop
        tmp = path + ".trim"
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as out:
            for i in infos:
                if i.filename in drop:
                    continue
                data = z.read(i)
                if i.filename == record[0]:
                    rows = [r for r in csv.reader(io.StringIO(data.decode())) if r]
                    rows = [r for r in rows if r[0] not in drop]
                    listed = {r[0] for r in rows}
                    assert listed == kept, (path, sorted(listed ^ kept)[:5])
                    buf = io.StringIO()
                    csv.writer(buf, lineterminator="\n").writerows(rows)
                    data = buf.getvalue().encode()
                info = zipfile.ZipInfo(i.filename, i.date_time)
                info.external_attr = i.external_attr
                info.create_system = i.create_system
                info.compress_type = zipfile.ZIP_DEFLATED if data else zipfile.ZIP_STORED
                out.writestr(info, data, compresslevel=9)
    before, after = os.path.getsize(path), os.path.getsize(tmp)
    os.replace(tmp, path)
    files = len([f for f in drop if not f.endswith("/")])
    print(f"trimmed {os.path.basename(path)}: {before} -> {after} bytes, {files} files dropped")
PYEOF
}
if [ "${1:-}" = "--trim" ]; then shift; trim "$@"; exit 0; fi

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
JAX_PLATFORMS=cpu "$PY" scripts/gpu_imports.py requirements ${IMPORT_LOG:-} 2>/dev/null > "$tmp/req.txt"
if [ "${1:-}" = "--list" ]; then cat "$tmp/req.txt"; exit 0; fi

fetch() {  # one requirement -> $tmp/all
  "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp --abi cp312 --abi abi3 --abi none \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform any \
    -d "$tmp/all" "$1" >/dev/null 2>&1 || { echo "could not fetch $1" >&2; return 1; }
}
mkdir -p "$tmp/all"
while read -r req; do fetch "$req"; done < "$tmp/req.txt"
# What the pinned mujoco wheel itself requires at run time (no extras), where the image lacks it.
image=$(cut -d= -f1 scripts/gpu_image_packages.txt | tr 'A-Z_.' 'a-z--')
for dep in $(unzip -p "$tmp"/all/mujoco-[0-9]*.whl '*.dist-info/METADATA' |
             sed -n 's/^Requires-Dist: \([A-Za-z0-9_.-]*\)\([^;]*\)$/\1\2/p' | tr -d ' '); do
  name=$(echo "$dep" | sed 's/[[<>=!~].*//' | tr 'A-Z_.' 'a-z--')
  if ! echo "$image" | grep -qx "$name" && ! ls "$tmp/all" | tr 'A-Z_.' 'a-z--' | grep -q "^$name-[0-9]"; then
    fetch "$dep" && echo "$dep (required by mujoco)" >> "$tmp/req.txt"
  fi
done
trim "$tmp"/all/*.whl
rm -rf "$DEST"
mkdir -p "$DEST"
cp "$tmp"/all/*.whl "$DEST"/
# The device copy of the tree has no git history: the runbook stamps results with this.
echo "$(git rev-parse --short HEAD)$(git diff --quiet HEAD -- . 2>/dev/null || echo -dirty)" > "$DEST/COMMIT"
echo "requirements:"; sed 's/^/  /' "$tmp/req.txt"
ls -l "$DEST" | awk 'NR > 1 {printf "  %9d  %s\n", $5, $9}'
wheels=$(du -cb "$DEST"/*.whl | tail -1 | cut -f1)
{
  echo "# $DEST/ as scripts/gpu_wheels.sh last built it: wheel, bytes; then their total. Carried"
  echo "# with every tracked file in one device command (64 MiB); tests/test_gpu_carry.py checks."
  for w in $(ls "$DEST" | grep '\.whl$' | LC_ALL=C sort); do echo "$w $(stat -c %s "$DEST/$w")"; done
  echo "total $wheels"
} > "$MANIFEST"
tracked=$(git ls-files -z | du -cb --files0-from=- 2>/dev/null | tail -1 | cut -f1)
echo "$DEST: $(ls "$DEST"/*.whl | wc -l) wheels, $((wheels / 1024)) KiB; tracked files $((tracked / 1024)) KiB;" \
  "together $(((wheels + tracked) / 1024)) KiB of $((LIMIT / 1024)) KiB"
[ $((wheels + tracked)) -le "$LIMIT" ] || { echo "too large for one command" >&2; exit 1; }
