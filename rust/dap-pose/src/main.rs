//! `dap-pose`: the deployment binary. Subcommands arrive with the runtime issue.

fn main() {
    println!("dap-pose {}", env!("CARGO_PKG_VERSION"));
}
