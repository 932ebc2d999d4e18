//! The `sim` binary re-runs itself with glibc's heap on transparent huge pages where the kernel
//! grants them on request, and not when told not to (`tpsp_sim::hugepages`).

use std::process::Command;

/// The `heap:` line of a tiny `sim bench`, run with `env` (and no inherited glibc tunables).
fn heap_line(env: &[(&str, &str)]) -> String {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_sim"));
    cmd.args(["bench", "--scenes", "gen:car_following@0..2", "--envs", "2", "--threads", "1"])
        .args(["--steps", "3", "--repeats", "1"])
        .env_remove("GLIBC_TUNABLES")
        .env_remove(tpsp_sim::hugepages::OPT_OUT_VAR)
        .env_remove("TPSP_HUGEPAGES_RERUN");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("sim runs");
    assert!(out.status.success(), "sim bench failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    stdout.lines().find(|l| l.starts_with("heap: ")).unwrap_or_else(|| panic!("no heap line in:\n{stdout}")).to_owned()
}

#[test]
fn heap_goes_on_huge_pages_where_the_kernel_grants_them_on_request() {
    let under_valgrind = std::env::var("LD_PRELOAD").is_ok_and(|v| v.contains("vgpreload"));
    let madvise = tpsp_sim::hugepages::kernel_mode().as_deref() == Some("madvise");
    let line = heap_line(&[]);
    if madvise && !under_valgrind && cfg!(target_env = "gnu") {
        assert!(line.contains("glibc.malloc.hugetlb=1 on"), "{line}");
    } else {
        eprintln!("SKIP: kernel THP mode is not madvise here ({line})");
    }
    let off = heap_line(&[(tpsp_sim::hugepages::OPT_OUT_VAR, "0")]);
    assert!(off.contains("glibc.malloc.hugetlb=1 off"), "{off}");
}

#[test]
fn a_users_glibc_tunables_are_left_alone() {
    let line = heap_line(&[("GLIBC_TUNABLES", "glibc.malloc.check=0")]);
    assert!(line.contains("glibc.malloc.hugetlb=1 off"), "{line}");
}
