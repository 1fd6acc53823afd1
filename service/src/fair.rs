//! Round-robin across clients for the requests waiting on a port.
//!
//! An iceoryx2 server's `receive` looks at its client connections in a fixed order and
//! returns the first request it finds, so clients that always have a request waiting (busy
//! batch clients) would keep every turn and the others would wait for as long as they stay
//! busy. Instead the service takes every request waiting on a port into a [`Fair`] queue (at
//! most a port's clients times the requests each may have in flight, allocated at start) and
//! serves them one client after another: the next turn goes to the waiting client whose id
//! follows the last one served, in a cycle, and a client's own requests keep their order. A
//! client that waits therefore waits for at most one turn of each other client waiting.

/// The requests waiting on a port, served round-robin by client (see the module docs).
#[derive(Debug)]
pub(crate) struct Fair<T> {
    /// Client id, arrival number, request.
    items: Vec<(u128, u64, T)>,
    /// The client served last.
    last: Option<u128>,
    arrivals: u64,
}

impl<T> Fair<T> {
    /// An empty queue for at most `capacity` requests (allocated now, never grown).
    pub(crate) fn with_capacity(capacity: usize) -> Self {
        Self {
            items: Vec::with_capacity(capacity.max(1)),
            last: None,
            arrivals: 0,
        }
    }

    /// Whether another request fits without growing the queue.
    pub(crate) fn has_room(&self) -> bool {
        self.items.len() < self.items.capacity()
    }

    /// Add a request of `client`. The caller checks [`Fair::has_room`] first; past the
    /// capacity the queue would grow (allocate), so a request that does not fit is handed
    /// back.
    pub(crate) fn push(&mut self, client: u128, item: T) -> Result<(), T> {
        if !self.has_room() {
            return Err(item);
        }
        self.arrivals = self.arrivals.wrapping_add(1);
        self.items.push((client, self.arrivals, item));
        Ok(())
    }

    /// How many requests of `client` wait.
    #[cfg(test)]
    pub(crate) fn waiting(&self, client: u128) -> usize {
        self.items.iter().filter(|i| i.0 == client).count()
    }

    /// The next request to serve: the oldest of the waiting client whose id follows the last
    /// one served (cyclically).
    pub(crate) fn pop(&mut self) -> Option<T> {
        let mut best: Option<(bool, u128, u64, usize)> = None;
        for (i, &(client, arrival, _)) in self.items.iter().enumerate() {
            // Clients after the last served come first (`false` sorts before `true`), then
            // by id, then by arrival.
            let wraps = self.last.is_some_and(|l| client <= l);
            let key = (wraps, client, arrival, i);
            if best.is_none_or(|b| (key.0, key.1, key.2) < (b.0, b.1, b.2)) {
                best = Some(key);
            }
        }
        let (_, client, _, i) = best?;
        self.last = Some(client);
        Some(self.items.swap_remove(i).2)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    #[test]
    fn clients_take_turns_and_each_keeps_its_order() {
        let mut q = Fair::with_capacity(16);
        // Client 1 queued four requests before clients 2 and 3 queued one each.
        for (c, r) in [
            (1, "1a"),
            (1, "1b"),
            (1, "1c"),
            (1, "1d"),
            (3, "3a"),
            (2, "2a"),
        ] {
            q.push(c, r).unwrap();
        }
        let order: Vec<_> = std::iter::from_fn(|| q.pop()).collect();
        assert_eq!(order, ["1a", "2a", "3a", "1b", "1c", "1d"]);
    }

    #[test]
    fn a_busy_client_that_refills_never_keeps_the_turn() {
        // Clients 1 and 2 always have a request waiting (refilled as soon as one is served);
        // client 3 has one. It is served within one turn of each other client.
        let mut q = Fair::with_capacity(8);
        q.push(1, 1).unwrap();
        q.push(2, 2).unwrap();
        let mut served = Vec::new();
        for turn in 0..10 {
            if turn == 3 {
                q.push(3, 3).unwrap();
            }
            let c = q.pop().unwrap();
            served.push(c);
            if c != 3 {
                q.push(c as u128, c).unwrap();
            }
        }
        let at = served.iter().position(|&c| c == 3).unwrap();
        assert!(at <= 3 + 2, "client 3 served at turn {at}: {served:?}");
        let ones = served.iter().filter(|&&c| c == 1).count();
        let twos = served.iter().filter(|&&c| c == 2).count();
        assert!(ones.abs_diff(twos) <= 1, "{served:?}");
    }

    #[test]
    fn a_full_queue_hands_the_request_back_and_never_grows() {
        let mut q = Fair::with_capacity(2);
        let cap = q.items.capacity();
        q.push(1, 'a').unwrap();
        q.push(2, 'b').unwrap();
        assert_eq!(q.push(3, 'c'), Err('c'));
        assert_eq!((q.waiting(1), q.waiting(3)), (1, 0));
        assert_eq!((q.items.len(), q.items.capacity()), (2, cap));
        assert_eq!(q.pop(), Some('a'));
        assert!(q.has_room());
    }
}
