//! `coordinator`: the front door of a TPSP run — `up` (serve, spawn and supervise the roles),
//! `stats`, `eval`, `plot`, the ladder, the benchmark and the experiment grid
//! (`tpsp_coordinator::cli`).

fn main() -> std::process::ExitCode {
    tpsp_coordinator::cli::main()
}
