# The 3-D catching run (`torchmi catch --config catch_iiwa`): the 7-DoF KUKA iiwa (shipped URDF
# and MJCF) learns to catch balls thrown in MuJoCo (tm.SerialMujocoWorld) with a MoMP of 4 3-D
# position DMPs (tm.serial_catching_momp; --model.init_args.momp '{"orientation": true}' for
# Cartesian position + orientation DMPs), by mental training: per cycle 20 physical throws in
# MuJoCo, capture (a gray-box world model of every flight so far, and the self-model: the nominal
# tm.nominal_body guess fitted to the MuJoCo executions), then 60 imagined throws executed by that
# learned self-model; 3 cycles, one per epoch.
# train/eval_success: held-out success on 100 fixed MuJoCo throws after each cycle.
# Needs MuJoCo (pip install 'mujoco>=4.0,<4.1'); ~30 s CPU.
name: catch_iiwa
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: -1
  deterministic: true
  log_every_n_steps: 1
model:
  class_path: torchmi.training.lightning_serial.SerialMentalTrainingRun
  init_args:
    eta: 20
    chi: 60
    cycles: 3
    n_eval: 100
    world_model: graybox
    seed: 0
