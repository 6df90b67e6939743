# Sourced by the other scripts: where the virtualenv is, and the build
# environment tch and pyo3 need. Not meant to be run.
segdoom_root=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")/.." >/dev/null && pwd)
# SEGDOOM_VENV keeps the virtualenv outside the clone (CI reuses one); the
# repository's .venv then links to it.
segdoom_venv=${SEGDOOM_VENV:-$segdoom_root/.venv}
segdoom_target=${CARGO_TARGET_DIR:-$segdoom_root/target}

segdoom_build_env() {
    local real
    real=$(readlink -f "$segdoom_venv")
    # torch-sys runs `python`/`python3` from PATH to find torch
    # (LIBTORCH_USE_PYTORCH); pyo3 links the venv's base libpython. Absolute,
    # canonical paths so every clone sharing a target dir sees the same values
    # and cargo does not rebuild for nothing.
    export VIRTUAL_ENV=$real
    export PATH=$real/bin:$PATH
    export LIBTORCH_USE_PYTORCH=1
    export PYO3_PYTHON=$real/bin/python
    export SEGDOOM_PYTHON=$real/bin/python
    export PYTHON_SYS_EXECUTABLE=$real/bin/python
}
