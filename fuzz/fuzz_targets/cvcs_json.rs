#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| sslcounter_geometry::fuzzing::cvcs_json(data));
