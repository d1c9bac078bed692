//! Entries by name in order of last use, each with its size in bytes: what every cache of the
//! service drops first when it is over its budget (frames on disk, frames in memory, warm
//! sessions). Insert, use and remove are O(log n); nothing scans the entries.

use std::collections::{BTreeMap, HashMap};

/// Names in order of last use, with their sizes and values.
pub struct Lru<V> {
    /// Per name: its use tick, its bytes, its value.
    by_name: HashMap<String, (u64, u64, V)>,
    /// Names by use tick, oldest first.
    by_use: BTreeMap<u64, String>,
    clock: u64,
    total: u64,
}

impl<V> Default for Lru<V> {
    fn default() -> Self {
        Lru { by_name: HashMap::new(), by_use: BTreeMap::new(), clock: 0, total: 0 }
    }
}

impl<V> Lru<V> {
    /// Puts `value` (of `len` bytes) under `name` as the most recently used, replacing any
    /// value it had.
    pub fn insert(&mut self, name: &str, len: u64, value: V) {
        self.remove(name);
        self.clock += 1;
        self.by_name.insert(name.to_string(), (self.clock, len, value));
        self.by_use.insert(self.clock, name.to_string());
        self.total += len;
    }

    /// `insert`, then drops the least recently used entries until the total is within
    /// `budget`; a value larger than the whole budget is not kept. Whether it was kept.
    pub fn keep(&mut self, name: &str, len: u64, value: V, budget: u64) -> bool {
        if len > budget {
            return false;
        }
        self.insert(name, len, value);
        self.shrink_to(budget);
        true
    }

    /// The value under `name`, which becomes the most recently used.
    pub fn get(&mut self, name: &str) -> Option<&V> {
        let (tick, _, value) = self.by_name.get_mut(name)?;
        self.clock += 1;
        if let Some(owned) = self.by_use.remove(tick) {
            self.by_use.insert(self.clock, owned);
        }
        *tick = self.clock;
        Some(value)
    }

    /// Forgets `name`; its bytes and value if it was there.
    pub fn remove(&mut self, name: &str) -> Option<(u64, V)> {
        let (tick, len, value) = self.by_name.remove(name)?;
        self.by_use.remove(&tick);
        self.total -= len.min(self.total);
        Some((len, value))
    }

    /// Bytes of all entries.
    pub fn total(&self) -> u64 {
        self.total
    }

    pub fn len(&self) -> usize {
        self.by_name.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_name.is_empty()
    }

    /// Names and bytes, least recently used first.
    pub fn oldest_first(&self) -> impl Iterator<Item = (&str, u64)> {
        self.by_use.values().map(|name| (name.as_str(), self.by_name.get(name).map_or(0, |e| e.1)))
    }

    /// Drops the least recently used entries until the total is at most `budget`; returns them.
    pub fn shrink_to(&mut self, budget: u64) -> Vec<(String, u64, V)> {
        let mut dropped = Vec::new();
        while self.total > budget {
            let Some((_, name)) = self.by_use.pop_first() else { break };
            if let Some((_, len, value)) = self.by_name.remove(&name) {
                self.total -= len.min(self.total);
                dropped.push((name, len, value));
            }
        }
        dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names<V>(lru: &Lru<V>) -> Vec<String> {
        lru.oldest_first().map(|(n, _)| n.to_string()).collect()
    }

    #[test]
    fn use_moves_an_entry_to_the_back_and_the_total_follows_every_change() {
        let mut lru = Lru::default();
        lru.insert("a", 10, 1);
        lru.insert("b", 20, 2);
        lru.insert("c", 30, 3);
        assert_eq!((names(&lru), lru.total()), (vec!["a".into(), "b".into(), "c".into()], 60));
        assert_eq!(lru.get("a"), Some(&1));
        assert_eq!(names(&lru), ["b", "c", "a"]);
        // Replacing a value moves it too, and counts its new size only.
        lru.insert("b", 5, 22);
        assert_eq!((names(&lru), lru.total()), (vec!["c".into(), "a".into(), "b".into()], 45));
        assert_eq!(lru.remove("c"), Some((30, 3)));
        assert_eq!(lru.remove("c"), None);
        assert_eq!(lru.get("zz"), None);
        assert_eq!((names(&lru), lru.total(), lru.len()), (vec!["a".into(), "b".into()], 15, 2));
    }

    #[test]
    fn shrinking_drops_the_least_recently_used_until_the_budget_holds() {
        let mut lru = Lru::default();
        for (i, name) in ["a", "b", "c", "d"].iter().enumerate() {
            lru.insert(name, 10, i);
        }
        lru.get("a");
        let dropped: Vec<String> = lru.shrink_to(25).into_iter().map(|(n, _, _)| n).collect();
        assert_eq!(dropped, ["b", "c"]);
        assert_eq!((names(&lru), lru.total()), (vec!["d".into(), "a".into()], 20));
        assert!(lru.shrink_to(20).is_empty());
        assert_eq!(lru.shrink_to(0).len(), 2);
        assert!(lru.is_empty() && lru.total() == 0);
    }
}
