# Small parameters for tests and CI: every notebook runs end to end in seconds.
01_toy_dmdc_bounds: {}
02_planar_quadrotor: {}
03_ground_effect_replay: {}
