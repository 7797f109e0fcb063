//! A zenoh subscriber that never returns from its callback: the "slow consumer" of the fault tests.
//! Runs as its own process so that the blocked zenoh threads are not the test's.
//! Usage: stuck-subscriber ENDPOINT KEYEXPR

use zenoh::Wait;

fn main() {
    let mut a = std::env::args().skip(1);
    let (endpoint, key) = (a.next().expect("ENDPOINT"), a.next().expect("KEYEXPR"));
    let session = ppgeo_tests::peer_session(&endpoint);
    let _sub = session
        .declare_subscriber(key)
        .callback(|_| std::thread::sleep(std::time::Duration::from_secs(3600)))
        .wait()
        .expect("subscribe");
    std::thread::sleep(std::time::Duration::from_secs(3600));
}
