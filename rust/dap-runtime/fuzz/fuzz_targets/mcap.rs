//! Fuzz target `mcap`: see dap_runtime::fuzz_entry::mcap.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dap_runtime::fuzz_entry::mcap(data));
