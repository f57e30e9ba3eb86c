//! The `simgap` command; see `simgap --help`.

fn main() -> std::process::ExitCode {
    simgap::model::tune_allocator();
    simgap::cli::main()
}
