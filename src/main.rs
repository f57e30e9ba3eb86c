//! The `simgap` command; see `simgap --help`.

fn main() -> std::process::ExitCode {
    simgap::cli::main()
}
