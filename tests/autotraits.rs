//! Model types are `Send + Sync`, so a service can share them across threads.

fn send_sync<T: Send + Sync>() {}

#[test]
fn model_types_are_send_and_sync() {
    send_sync::<lsogp::Lsogp>();
    send_sync::<lsogp::Params>();
    send_sync::<lsogp::ValidParams>();
    send_sync::<lsogp::Workspace>();
    send_sync::<lsogp::LocalLearner>();
    send_sync::<lsogp::Stats>();
    send_sync::<lsogp::LearnError>();
    send_sync::<lsogp::PredictError>();
    send_sync::<lsogp::RestoreError>();
}
