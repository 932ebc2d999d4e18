//! `actor`: joins the coordinator, keeps its lease, follows policy versions, prefetches scene
//! assignments, runs E envs with batched inference and delivers each filled trajectory chunk to
//! the learner; reports finished episodes to the coordinator (`tpsp_actor::worker`). Also
//! evaluation, the two-stage benchmark and its stage-2 search, renders, and the transport
//! benchmark (`tpsp_actor::cli`).

fn main() -> std::process::ExitCode {
    tpsp_actor::cli::main()
}
