# The paper's experiment at 100 Hz (Section IV.B): y_r = 1 + sin(w t - pi/2) um with the
# paper's gains at T_s = 10 us. SI units; floats with a dot (YAML reads 1e-3 as a string).
/**:
  ros__parameters:
    sample_period_s: 1.0e-05
    input_voltage_min_v: -2.0  # the amplifier's input limits (hardware, as the plant's)
    input_voltage_max_v: 12.0
reference_generator:
  ros__parameters:
    waveform: sine
    frequency_hz: 100.0
    amplitude_m: 1.0e-06
    offset_m: 1.0e-06
    phase_rad: -1.5707963267948966
ude_controller:
  ros__parameters:
    design_model:
      first_order_pole_rad_s: 188495.5592153876  # a = 60000 pi
      first_order_gain_m_per_v_s: 0.8168140899333463  # b = 260000 pi um/(V s)
    reference_model_pole_rad_s: 157079.63267948964  # a_m = 50000 pi
    reference_model_gain_rad_s: 157079.63267948964  # b_m = 50000 pi
    error_gain_per_s: 200000.0  # k
    filter_alpha_rad_s: 1000.0  # alpha
    internal_model_frequency_hz: 100.0
    internal_model_harmonics: [1]
    internal_model_alpha_rad_s: [5654.8667764616275]  # alpha_1 = 1800 pi
    internal_model_beta_rad2_s2: [7994379.56488238]  # beta_1 = 810000 pi^2
    voltage_min_v: -2.0
    voltage_max_v: 12.0
    anti_windup: True
