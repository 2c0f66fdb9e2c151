# ude-piezo design --tune --preset default --frequency 100 --set controller.reference_path=trajectory --set reference.ramp_in_s=0.05 --tune-duration 0.3 --startup-weight 0.05
# (tuning run of 0.3 s) RMS e_m 3.08 nm, RMS e_r 3.08 nm, start-up max |e_r| 28.1 nm (paper gains: RMS e_m 10.02 nm)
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
    design_model:
      first_order_pole_rad_s: 188495.5592153876
      first_order_gain_m_per_v_s: 0.8168140899333463
    reference_model_pole_rad_s: 157079.63267948964
    reference_model_gain_rad_s: 157079.63267948964
    error_gain_per_s: 208212.3899098536
    filter_alpha_rad_s: 230.87368545840215
    internal_model_frequency_hz: 100.0
    internal_model_harmonics: [1, 3, 5]
    internal_model_alpha_rad_s: [101.25266652851313, 114.6505237062139, 183.52307972623817]
    internal_model_beta_rad2_s2: [258970.25629062773, 3792726.246154422, 10400375.171859471]
    voltage_min_v: -2.0
    voltage_max_v: 12.0
    input_voltage_min_v: -2.0
    input_voltage_max_v: 12.0
    anti_windup: true
    reference_path: 'trajectory'
