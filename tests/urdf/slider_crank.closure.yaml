independent_joint: crank
loops:
  - {name: pin, frame_a: pin_a, frame_b: slider}
contact_frame: pin_a
human_joints: []
