# hosm_ros bench calibration (hosm_ros.drivers.calibration): the I/O board's unit
# conversions. Not a ROS parameter file: hardware_driver reads it through its
# `calibration_file` parameter, fake_daq through `--calibration`.
#
# Sensors: value = offset + gain * volts, valid for v_min <= volts <= v_max (a reading
# outside is a sensor fault: the driver publishes NaN for it); an ADC of adc_bits bits
# over [v_min, v_max] (0: no quantization).
# Valves: counts = zero + round(u / full_scale * 2^(bits - 1)), clamped to the DAC.
#
# These numbers match the simulator's default sensors (hosm_ros.core.plant.PlantParams):
# position 16-bit over the 500 mm stroke (7.63 um), pressures 16-bit over 0-10 bar
# absolute (15.3 Pa). The simulator does not quantize velocity; here its 16-bit ADC step
# is 61 um/s, 1/16 of the 1 mm/s sensor noise.
description: simulated bench (defaults of hosm_ros.core.plant.PlantParams)

sensors:
  position:           # potentiometer over the stroke, 0 m at mid-stroke, + as chamber P grows
    gain: 0.05        # m/V: 0-10 V over 0.5 m
    offset: -0.25     # m at 0 V (the end with chamber P smallest)
    v_min: 0.0        # V
    v_max: 10.0       # V
    adc_bits: 16      # 10 V / 65536 = 153 uV = 7.63 um
  velocity:           # analog differentiator of the potentiometer
    gain: 0.2         # (m/s)/V: +-10 V over +-2 m/s
    offset: 0.0       # m/s at 0 V
    v_min: -10.0      # V
    v_max: 10.0       # V
    adc_bits: 16      # 20 V / 65536 = 305 uV = 61 um/s
  pressure_p:         # chamber P transmitter, absolute
    gain: 1.0e+5      # Pa/V: 0-10 V over 0-10 bar
    offset: 0.0       # Pa at 0 V
    v_min: 0.0        # V
    v_max: 10.0       # V
    adc_bits: 16      # 153 uV = 15.3 Pa
  pressure_n:         # chamber N transmitter, absolute
    gain: 1.0e+5      # Pa/V
    offset: 0.0       # Pa at 0 V
    v_min: 0.0        # V
    v_max: 10.0       # V
    adc_bits: 16      # 15.3 Pa

valves:
  u_p:                # chamber-P servovalve input; u > 0 fills chamber P
    bits: 16          # DAC resolution
    full_scale: 10.0  # V at 2^15 counts: +-10 V, 305 uV a count
    zero: 0           # counts at 0 V (two's complement: -32768 .. 32767)
  u_n:                # chamber-N servovalve input; u > 0 fills chamber N
    bits: 16
    full_scale: 10.0  # V
    zero: 0
