#!/usr/bin/env bash
# Downloads the cp312 wheels the GPU machine lacks (it has jax, flax, optax, orbax,
# transformers, torch, absl, etils, protobuf, wrapt, six, psutil) into .carry/wheels, an
# ignored folder that a device call carries; scripts/device_env.sh installs them there.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .carry/wheels
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_24_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .carry/wheels \
  ml-collections==1.1.0 mujoco==3.17.0 mujoco-mjx==3.17.0 trimesh==5.2.5 glfw pyopengl \
  tensorflow-datasets==4.9.10 array-record==0.10.0 dm-tree immutabledict \
  simple-parsing tensorflow-metadata toml termcolor docstring-parser tensorboardX flatbuffers
# promise ships only a source archive: build its (pure-python) wheel here
python3 -m pip wheel -q --no-deps -w .carry/wheels promise==2.3
du -sh .carry/wheels
