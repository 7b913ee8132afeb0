# The default run: MuJoCo, the physical task of DESIGN §1. Every value not written here takes the
# built-in default; `peghole config show` prints them all, `peghole config schema` documents them.
backend:
  kind: mujoco
scene:
  seed: 0
