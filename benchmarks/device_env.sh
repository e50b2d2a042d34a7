# Sourced by the device scripts: the carried wheels (.wheels/) into /tmp/site and on
# PYTHONPATH beside the repo, unbuffered output, and the machine's cards and cores.
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .wheels/*.whl >/dev/null 2>&1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi -L; nproc
