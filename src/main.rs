//! The `sight` command-line tool.

fn main() -> std::process::ExitCode {
    sight::cli::main()
}
