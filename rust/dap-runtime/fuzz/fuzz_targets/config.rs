//! Fuzz target `config`: see dap_runtime::fuzz_entry::config.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dap_runtime::fuzz_entry::config(data));
