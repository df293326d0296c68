//! The `sight` command-line tool.

fn main() -> std::process::ExitCode {
    sight::util::keep_workers_spinning();
    sight::cli::main()
}
