//! Repeated fields are counted on the wire before prost builds them (src/service/wire.rs): a
//! message of 2,000,000 empty `EgoState`s (4 MB on the wire, about 112 MB once decoded) is
//! refused with INVALID_ARGUMENT naming the field, and the server's peak memory does not move.
mod common;
use dap::proto::planner_client::PlannerClient;
use dap::proto::{EgoState, PlanRequest};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_empty_entries_is_refused_before_it_is_decoded() {
    let s = common::start(&common::model_dir(), &[]).await;
    let pid = s.child.id();
    let mut c = PlannerClient::new(s.channel().await);
    let good = common::scene_request(&common::fixtures().scenes[0]);
    c.plan(good.clone()).await.expect("plan");
    let before = common::proc_mib(pid, "VmHWM");
    let flood = PlanRequest { ego_history: vec![EgoState::default(); 2_000_000], ..Default::default() };
    let e = c.plan(flood).await.expect_err("refused");
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert_eq!(e.message(), "ego_history: expected at most 256 entries, got 2000000");
    let after = common::proc_mib(pid, "VmHWM");
    println!("peak RSS {before:.1} -> {after:.1} MiB across a 4 MB message of 2,000,000 empty EgoStates");
    assert!(after - before < 48.0, "peak RSS grew by {:.1} MiB: the entries were built", after - before);
    c.plan(good).await.expect("the server still plans");
}
