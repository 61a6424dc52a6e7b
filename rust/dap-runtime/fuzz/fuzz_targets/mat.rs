//! Fuzz target `mat`: see dap_runtime::fuzz_entry::mat.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dap_runtime::fuzz_entry::mat(data));
