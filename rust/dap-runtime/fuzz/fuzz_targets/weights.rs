//! Fuzz target `weights`: see dap_runtime::fuzz_entry::weights.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dap_runtime::fuzz_entry::weights(data));
