independent_joint: crank
loops:
  - {name: pin, frame_a: tip_a, frame_b: tip_b}
contact_frame: tip_a
human_joints: []
