independent_joint: crank
loops:
  - {name: loop1, frame_a: loop1_a, frame_b: loop1_b}
  - {name: loop2, frame_a: loop2_a, frame_b: loop2_b}
  - {name: loop3, frame_a: loop3_a, frame_b: loop3_b}
contact_frame: fingertip
human_joints: [mcp, pip, dip]
actuator: {rotor_inertia_kg_m2: 5.0e-08, gear_ratio: 64.0}
