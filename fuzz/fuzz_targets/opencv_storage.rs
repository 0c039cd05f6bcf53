#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| sslcounter_geometry::fuzzing::opencv_storage(data));
