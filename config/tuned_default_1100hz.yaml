# ude-piezo design --tune --preset default --frequency 1100: RMS e_m 20.72 nm (paper gains 34.67 nm)
/**:
  ros__parameters:
    sample_period_s: 1.0e-05
    input_voltage_min_v: -2.0  # the amplifier's input limits (hardware, as the plant's)
    input_voltage_max_v: 12.0
reference_generator:
  ros__parameters:
    waveform: 'sine'
    frequency_hz: 1100.0
    amplitude_m: 1.0e-06
    offset_m: 1.0e-06
    phase_rad: -1.5707963267948966
    step_time_s: 0.0
    chirp_stop_hz: 2000.0
    chirp_duration_s: 0.5
    multisine_frequencies_hz: [100.0, 300.0]
    multisine_amplitudes_m: [1.0e-06, 2.0e-07]
    samples_file: ''
ude_controller:
  ros__parameters:
    model_pole_rad_s: 188495.5592153876
    model_gain_m_per_v_s: 0.8168140899333463
    reference_model_pole_rad_s: 157079.63267948964
    reference_model_gain_rad_s: 157079.63267948964
    error_gain_per_s: 138128.19915102315
    filter_alpha_rad_s: 176.62455119059715
    internal_model_frequency_hz: 1100.0
    internal_model_harmonics: [1]
    internal_model_alpha_rad_s: [428.5597708119638]
    internal_model_beta_rad2_s2: [42808136.44968317]
    voltage_min_v: -2.0
    voltage_max_v: 12.0
    anti_windup: true
