# Sourced at the start of a GPU-machine command (carry .carry/wheels):
#   source scripts/device_env.sh
# installs the carried wheels into /tmp/site for that machine's python3 and puts the
# checkout on PYTHONPATH. NCCL's NVLink multicast stays off.
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site .carry/wheels/*.whl || return 1
export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
export NCCL_NVLS_ENABLE=0 PYTHONUNBUFFERED=1
