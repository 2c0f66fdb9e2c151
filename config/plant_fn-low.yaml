# Plant preset 'fn-low' of the simulated P-753 (DESIGN.md 5: an assumption, the paper
# gives no plant numbers). Hysteresis on the piezo voltage (amplifier output).
# The amplifier's input limits (hardware) in /**: the plant enforces them, and the controller's
# command limits must lie within them (it refuses to start otherwise).
/**:
  ros__parameters:
    input_voltage_min_v: -2.0
    input_voltage_max_v: 12.0
piezo_plant:
  ros__parameters:
    sample_period_s: 1.0e-05
    input_delay_samples: 1
    amplifier_gain: 10.0
    resonance_frequency_hz: 2320.0
    damping_ratio: 0.15
    hysteresis_thresholds_v: [0.0, 3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 24.0, 27.0]
    hysteresis_weights_m_per_v: [6.55e-08, 4.585e-08, 3.2095e-08, 2.2466499999999995e-08, 1.5726549999999995e-08, 1.1008584999999996e-08, 7.706009499999998e-09, 5.394206649999997e-09, 3.775944654999998e-09, 2.6431612584999986e-09]
    hysteresis_linear_gain_m_per_v: 1.311e-07
    hysteresis_rate_coefficient_s: 1.5e-05
    sensor_resolution_m: 1.2e-09
    sensor_noise_std_m: 0.0
    noise_seed: 0
