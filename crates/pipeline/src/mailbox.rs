//! The hand-off in front of the compute stage: a bounded mailbox with a declared overload
//! policy.
//!
//! With [`OverloadPolicy::NewestWins`] and capacity 1 it is a one-slot "latest" mailbox: a
//! `put` never waits; when the mailbox is full the *oldest* waiting item is displaced and
//! returned to the caller (who counts it as dropped). With [`OverloadPolicy::Block`] `put`
//! waits for room (back-pressure, nothing is dropped). `take` waits for an item and returns
//! `None` once the mailbox is closed and empty.

use std::collections::VecDeque;
use std::sync::Mutex;

use tokio::sync::Notify;

use crate::config::OverloadPolicy;

#[derive(Debug)]
struct State<T> {
    items: VecDeque<T>,
    closed: bool,
    /// Items taken so far (the next take's number).
    taken: u64,
}

/// A bounded multi-producer multi-consumer mailbox (see the module docs).
#[derive(Debug)]
pub struct Mailbox<T> {
    capacity: usize,
    policy: OverloadPolicy,
    state: Mutex<State<T>>,
    /// Signalled when an item arrives or the mailbox closes.
    items_ready: Notify,
    /// Signalled when room frees up or the mailbox closes.
    room_ready: Notify,
}

/// What `put` did.
#[derive(Debug, PartialEq, Eq)]
pub enum PutOutcome<T> {
    /// Stored; nothing displaced.
    Stored,
    /// Stored; this older item was displaced (newest-wins policy).
    Displaced(T),
    /// The mailbox is closed; the item is handed back.
    Closed(T),
}

impl<T> Mailbox<T> {
    /// A mailbox holding at most `capacity` items (at least 1).
    pub fn new(capacity: usize, policy: OverloadPolicy) -> Self {
        Self {
            capacity: capacity.max(1),
            policy,
            state: Mutex::new(State {
                items: VecDeque::new(),
                closed: false,
                taken: 0,
            }),
            items_ready: Notify::new(),
            room_ready: Notify::new(),
        }
    }

    /// The policy.
    pub fn policy(&self) -> OverloadPolicy {
        self.policy
    }

    /// Items waiting.
    pub fn len(&self) -> usize {
        self.state.lock().map(|s| s.items.len()).unwrap_or(0)
    }

    /// Whether nothing waits.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<T>> {
        // A panic while holding this lock cannot leave the queue inconsistent (every critical
        // section is a single VecDeque operation), so a poisoned lock is still usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Stores `item` under the policy. With `NewestWins` this never waits.
    pub async fn put(&self, item: T) -> PutOutcome<T> {
        let mut item = Some(item);
        loop {
            let notified = self.room_ready.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut s = self.lock();
                let Some(it) = item.take() else {
                    // Unreachable: `item` is refilled before every retry.
                    return PutOutcome::Stored;
                };
                if s.closed {
                    return PutOutcome::Closed(it);
                }
                if s.items.len() < self.capacity {
                    s.items.push_back(it);
                    drop(s);
                    self.items_ready.notify_one();
                    return PutOutcome::Stored;
                }
                match self.policy {
                    OverloadPolicy::NewestWins => {
                        let old = s.items.pop_front();
                        s.items.push_back(it);
                        drop(s);
                        self.items_ready.notify_one();
                        return match old {
                            Some(o) => PutOutcome::Displaced(o),
                            None => PutOutcome::Stored,
                        };
                    }
                    OverloadPolicy::Block => item = Some(it),
                }
            }
            notified.await;
        }
    }

    /// The oldest waiting item; waits for one. `None` once closed and empty.
    pub async fn take(&self) -> Option<T> {
        self.take_numbered().await.map(|(_, it)| it)
    }

    /// Like [`Mailbox::take`], with the item's number in take order (0, 1, 2, ... over all
    /// takers), so that results computed in parallel can be put back in that order.
    pub async fn take_numbered(&self) -> Option<(u64, T)> {
        loop {
            let notified = self.items_ready.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut s = self.lock();
                if let Some(it) = s.items.pop_front() {
                    let number = s.taken;
                    s.taken += 1;
                    let more = !s.items.is_empty();
                    drop(s);
                    self.room_ready.notify_one();
                    if more {
                        // Pass the wake-up on so a second taker does not sleep on an item.
                        self.items_ready.notify_one();
                    }
                    return Some((number, it));
                }
                if s.closed {
                    return None;
                }
            }
            notified.await;
        }
    }

    /// Closes the mailbox: waiting items can still be taken, new ones are refused, and every
    /// waiter wakes.
    pub fn close(&self) {
        self.lock().closed = true;
        self.items_ready.notify_waiters();
        self.room_ready.notify_waiters();
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use tokio::time::timeout;

    use super::*;

    const T: Duration = Duration::from_secs(5);

    #[tokio::test(start_paused = true)]
    async fn newest_wins_displaces_the_oldest_and_never_waits() {
        let m = Mailbox::new(1, OverloadPolicy::NewestWins);
        assert_eq!(timeout(T, m.put(1)).await, Ok(PutOutcome::Stored));
        assert_eq!(timeout(T, m.put(2)).await, Ok(PutOutcome::Displaced(1)));
        assert_eq!(timeout(T, m.put(3)).await, Ok(PutOutcome::Displaced(2)));
        assert_eq!(m.len(), 1);
        assert_eq!(timeout(T, m.take()).await, Ok(Some(3)));
        assert!(m.is_empty());
    }

    #[tokio::test(start_paused = true)]
    async fn capacity_two_keeps_the_two_newest_in_order() {
        let m = Mailbox::new(2, OverloadPolicy::NewestWins);
        for i in 0..5 {
            let out = timeout(T, m.put(i)).await.expect("put never waits");
            assert_eq!(
                out,
                if i < 2 {
                    PutOutcome::Stored
                } else {
                    PutOutcome::Displaced(i - 2)
                }
            );
        }
        assert_eq!(timeout(T, m.take()).await, Ok(Some(3)));
        assert_eq!(timeout(T, m.take()).await, Ok(Some(4)));
    }

    #[tokio::test(start_paused = true)]
    async fn take_waits_for_a_put_from_another_task() {
        let m = Arc::new(Mailbox::new(1, OverloadPolicy::NewestWins));
        let m2 = m.clone();
        let producer = tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(300)).await;
            m2.put(42).await
        });
        let start = tokio::time::Instant::now();
        assert_eq!(timeout(T, m.take()).await, Ok(Some(42)));
        assert_eq!(start.elapsed(), Duration::from_millis(300));
        assert_eq!(
            timeout(T, producer).await.expect("no timeout").ok(),
            Some(PutOutcome::Stored)
        );
    }

    #[tokio::test(start_paused = true)]
    async fn block_policy_applies_back_pressure_without_dropping() {
        let m = Arc::new(Mailbox::new(1, OverloadPolicy::Block));
        assert_eq!(timeout(T, m.put(1)).await, Ok(PutOutcome::Stored));
        // Full: a second put waits (times out) ...
        assert!(timeout(Duration::from_millis(100), m.put(2)).await.is_err());
        // ... until a consumer makes room.
        let m2 = m.clone();
        let consumer = tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(50)).await;
            let a = m2.take().await;
            let b = m2.take().await;
            (a, b)
        });
        assert_eq!(timeout(T, m.put(3)).await, Ok(PutOutcome::Stored));
        let (a, b) = timeout(T, consumer)
            .await
            .expect("no timeout")
            .expect("join");
        assert_eq!((a, b), (Some(1), Some(3)));
    }

    #[tokio::test(start_paused = true)]
    async fn close_wakes_takers_and_refuses_puts_but_drains() {
        let m = Arc::new(Mailbox::new(1, OverloadPolicy::NewestWins));
        let waiters: Vec<_> = (0..3)
            .map(|_| {
                let m = m.clone();
                tokio::spawn(async move { m.take().await })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(10)).await;
        m.close();
        for w in waiters {
            assert_eq!(timeout(T, w).await.expect("woken").ok(), Some(None::<u32>));
        }
        assert_eq!(timeout(T, m.put(5)).await, Ok(PutOutcome::Closed(5)));

        let m = Mailbox::new(1, OverloadPolicy::Block);
        assert_eq!(timeout(T, m.put(7)).await, Ok(PutOutcome::Stored));
        m.close();
        assert_eq!(timeout(T, m.take()).await, Ok(Some(7)));
        assert_eq!(timeout(T, m.take()).await, Ok(None));
    }

    #[tokio::test(start_paused = true)]
    async fn two_takers_both_get_items() {
        let m = Arc::new(Mailbox::new(2, OverloadPolicy::NewestWins));
        let takers: Vec<_> = (0..2)
            .map(|_| {
                let m = m.clone();
                tokio::spawn(async move { m.take().await })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(10)).await;
        assert_eq!(m.put(1).await, PutOutcome::Stored);
        assert_eq!(m.put(2).await, PutOutcome::Stored);
        let mut got = Vec::new();
        for t in takers {
            got.push(timeout(T, t).await.expect("woken").expect("join"));
        }
        got.sort();
        assert_eq!(got, vec![Some(1), Some(2)]);
    }

    #[tokio::test(start_paused = true)]
    async fn takes_are_numbered_in_take_order_across_takers() {
        let m = Arc::new(Mailbox::new(4, OverloadPolicy::NewestWins));
        for i in 0..6 {
            m.put(i).await;
        }
        // 0 and 1 were displaced; numbers count takes, not puts.
        assert_eq!(timeout(T, m.take_numbered()).await, Ok(Some((0, 2))));
        let m2 = m.clone();
        let other = tokio::spawn(async move { m2.take_numbered().await });
        assert_eq!(
            timeout(T, other).await.expect("no timeout").ok(),
            Some(Some((1, 3)))
        );
        assert_eq!(timeout(T, m.take()).await, Ok(Some(4)));
        assert_eq!(timeout(T, m.take_numbered()).await, Ok(Some((3, 5))));
    }
}
