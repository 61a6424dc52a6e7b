//! Fuzz target `cdr`: see dap_runtime::fuzz_entry::cdr.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dap_runtime::fuzz_entry::cdr(data));
