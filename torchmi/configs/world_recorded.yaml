# World model of the 56 real Jugglebot arcs shipped with torchmi (tm.jugglebot_throws(), 300 Hz
# mocap): gray-box dynamics fitted to 42 arcs, 14 held out (val/test). Made the shipped
# checkpoint torchmi/checkpoints/world_recorded.ckpt.
# Run: torchmi fit --config configs/world_recorded.yaml   (about ten seconds on a CPU)
name: world_recorded
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 1
  max_epochs: -1
  deterministic: true
  log_every_n_steps: 1
model:
  class_path: torchmi.training.lightning.WorldModelRun
  init_args:
    model:
      class_path: torchmi.world.WorldModel
      init_args:
        kind: graybox
        dt: 0.05
        hidden: 32
    n_iter: 30
    n_physics: 20
    observed: 0.4
data:
  class_path: torchmi.training.data.RecordedThrowsData
  init_args:
    val_fraction: 0.25
    seed: 0
