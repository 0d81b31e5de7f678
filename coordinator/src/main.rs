//! `clustrace`: render glTF scenes with deferred, clustered path tracing.

fn main() -> std::process::ExitCode {
    clustrace_coordinator::cli::main()
}
