# The tuned UDE of config/tuned_default_100hz.yaml (its gains unchanged) with the harmonic suppression on:
# the UDE-aware inverse feedforward of the design model and the robust learning (core/suppression.py).
# Its design model is the nominal P-753: see README "Harmonic suppression" for the same run with a wrong one.
# ude-piezo design --tune --preset default --frequency 100 --set controller.reference_path=trajectory --set reference.ramp_in_s=0.05 --tune-duration 0.3 --startup-weight 0.05 --budget 300 --time-limit 0 --seed 0 --first-order keep
# (tuning run of 0.3 s, stopped by budget) RMS e_m 3.14 nm, RMS e_r 3.14 nm, start-up max |e_r| 28.1 nm (paper gains: RMS e_m 10.02 nm)
/**:
  ros__parameters:
    sample_period_s: 1.0e-05
reference_generator:
  ros__parameters:
    waveform: 'sine'
    frequency_hz: 100.0
    amplitude_m: 1.0e-06
    offset_m: 1.0e-06
    phase_rad: -1.5707963267948966
    step_time_s: 0.0
    chirp_stop_hz: 2000.0
    chirp_duration_s: 0.5
    multisine_frequencies_hz: [100.0, 300.0]
    multisine_amplitudes_m: [1.0e-06, 2.0e-07]
    samples_file: ''
    ramp_in_s: 0.05
    travel_min_m: 0.0
    travel_max_m: 3.8e-05
ude_controller:
  ros__parameters:
    reference_model_pole_rad_s: 157079.63267948964
    reference_model_gain_rad_s: 157079.63267948964
    error_gain_per_s: 198921.9039940973
    filter_alpha_rad_s: 308.7309064373158
    internal_model_frequency_hz: 100.0
    internal_model_harmonics: [1, 3, 5]
    internal_model_alpha_rad_s: [145.78914623460818, 238.75163471510413, 85.0996998531248]
    internal_model_beta_rad2_s2: [176233.1954672934, 4124030.3508373145, 10104539.918753095]
    voltage_min_v: -2.0
    voltage_max_v: 12.0
    input_voltage_min_v: -2.0
    input_voltage_max_v: 12.0
    anti_windup: true
    reference_path: 'trajectory'
    internal_model_correction: true
    design_model:
      first_order_pole_rad_s: 188495.5592153876
      first_order_gain_m_per_v_s: 0.8168140899333463
      hysteresis_thresholds_v: [0.0, 3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 24.0, 27.0]
      hysteresis_weights_m_per_v: [6.55e-08, 4.585e-08, 3.2095e-08, 2.2466499999999995e-08, 1.5726549999999995e-08, 1.1008584999999996e-08, 7.706009499999998e-09, 5.394206649999997e-09, 3.775944654999998e-09, 2.6431612584999986e-09]
      hysteresis_linear_gain_m_per_v: 1.311e-07
      amplifier_gain: 10.0
      resonance_frequency_hz: 2900.0
      damping_ratio: 0.15
    harmonic_suppression:
      feedforward: true
      feedforward_lookahead_samples: 2.0
      feedforward_difference_samples: 6
      learning: true
      learning_gain: 0.5
      learning_cutoff_hz: 10000.0
      learning_block_s: 0.0
      learning_delay_samples: 1
      learning_reset_ratio: 4.0
      learning_reset_floor_m: 5.0e-09
