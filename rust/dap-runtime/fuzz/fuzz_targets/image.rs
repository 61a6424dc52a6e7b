//! Fuzz target `image`: see dap_runtime::fuzz_entry::image.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dap_runtime::fuzz_entry::image(data));
