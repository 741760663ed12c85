//! HG-C1400 laser displacement sensor on a 10-bit ADC: 400 ± 200 mm over the 0–5 V analog output,
//! so `range_mm = 200 + 400·adc/1024` (steps of 0.39 mm).

pub const ADC_BITS: u32 = 10;
pub const ADC_MAX: u16 = (1 << ADC_BITS) - 1;
pub const RANGE_MIN_MM: f64 = 200.0;
pub const RANGE_SPAN_MM: f64 = 400.0;

/// ADC code to range, mm.
pub fn adc_to_mm(adc: u16) -> f64 {
    RANGE_MIN_MM + RANGE_SPAN_MM * f64::from(adc.min(ADC_MAX)) / 1024.0
}

/// Range to the ADC code the converter would produce (clamped to the ADC's span).
pub fn mm_to_adc(range_mm: f64) -> u16 {
    let code = ((range_mm - RANGE_MIN_MM) * 1024.0 / RANGE_SPAN_MM).round();
    code.clamp(0.0, f64::from(ADC_MAX)) as u16
}

/// One ADC step, mm.
pub const STEP_MM: f64 = RANGE_SPAN_MM / 1024.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaling_matches_the_documented_formula() {
        assert_eq!(adc_to_mm(0), 200.0);
        assert_eq!(adc_to_mm(512), 400.0);
        assert!((adc_to_mm(1023) - 599.609375).abs() < 1e-9);
        for adc in [0u16, 1, 100, 512, 1000, 1023] {
            assert_eq!(mm_to_adc(adc_to_mm(adc)), adc);
        }
        assert_eq!(mm_to_adc(-5.0), 0);
        assert_eq!(mm_to_adc(900.0), 1023);
    }
}
