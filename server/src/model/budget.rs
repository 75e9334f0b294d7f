//! Budgets per tenant (per UTC day and in total) and per episode, in USD and tokens.
//!
//! A call reserves an upper bound of its spend before it is made (see
//! `ModelLayer`'s estimate: the input estimate with a margin plus `max_tokens`) and settles
//! the reported figure after (or releases the reservation when it fails without using
//! tokens). A call is admitted only when what is spent, plus what is reserved, plus its own
//! reservation fits under every applicable limit: however many calls race, spend stays
//! under the limit as long as each call spends at most its reservation. A call kept out
//! only by other calls' reservations waits (a while) for them to settle, so calls are
//! refused once spend itself is within a reservation of the limit.
//!
//! Spend survives a restart: an account is seeded from the ledger the first time it is
//! touched.
//!
//! On PostgreSQL (replicas sharing one database) the book is rows, not memory: accounts in
//! `budget_accounts`, reservations in `budget_reservations` with an expiry (a killed
//! replica's reservations run out after [`SHARED_RESERVATION_TTL`]). A reservation is checked
//! and written in one transaction holding the accounts' advisory locks, so replicas admit
//! calls one after another against the same figures: no more overshoot across replicas
//! than within one. A settlement moves the reservation into the account's spend in one
//! transaction, so spend is never in neither.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::Deserialize;

#[cfg(feature = "postgres")]
use super::database::{PgModelDb, pg_error};
use super::error::{BudgetScope, ModelError};
use super::ledger::{Ledger, UsageFilter};
use super::usage::Cost;
#[cfg(feature = "postgres")]
use crate::store::postgres::PgError;

/// A limit in USD and/or tokens (input + output). `None`: unlimited.
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BudgetLimits {
    pub usd: Option<f64>,
    pub tokens: Option<u64>,
}

impl BudgetLimits {
    pub fn is_unlimited(&self) -> bool {
        self.usd.is_none() && self.tokens.is_none()
    }
}

/// A tenant's budgets.
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TenantBudget {
    pub daily: BudgetLimits,
    pub total: BudgetLimits,
}

#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum Scope {
    TenantDay { tenant: String, day: u64 },
    TenantTotal { tenant: String },
    Episode { tenant: String, episode: String },
}

impl Scope {
    fn describe(&self, unit: &str) -> String {
        match self {
            Scope::TenantDay { tenant, .. } => format!("tenant {tenant:?} daily {unit} budget"),
            Scope::TenantTotal { tenant } => format!("tenant {tenant:?} total {unit} budget"),
            Scope::Episode { episode, .. } => format!("episode {episode:?} {unit} budget"),
        }
    }

    fn owner(&self) -> BudgetScope {
        match self {
            Scope::TenantDay { .. } | Scope::TenantTotal { .. } => BudgetScope::Tenant,
            Scope::Episode { .. } => BudgetScope::Episode,
        }
    }

    /// The account's name in the shared book.
    #[cfg(feature = "postgres")]
    fn key(&self) -> String {
        match self {
            Scope::TenantDay { tenant, day } => format!("day/{day}/{tenant}"),
            Scope::TenantTotal { tenant } => format!("total/{tenant}"),
            Scope::Episode { tenant, episode } => format!("episode/{tenant}/{episode}"),
        }
    }

    fn filter(&self) -> UsageFilter {
        match self {
            Scope::TenantDay { tenant, day } => UsageFilter {
                tenant: Some(tenant.clone()),
                since: Some(day_start(*day)),
                until: Some(day_start(day.saturating_add(1))),
                ..Default::default()
            },
            Scope::TenantTotal { tenant } => UsageFilter {
                tenant: Some(tenant.clone()),
                ..Default::default()
            },
            Scope::Episode { tenant, episode } => UsageFilter {
                tenant: Some(tenant.clone()),
                episode: Some(episode.clone()),
                ..Default::default()
            },
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Account {
    spent_cost: u64,
    spent_tokens: u64,
    reserved_cost: u64,
    reserved_tokens: u64,
}

struct Inner {
    tenants: Mutex<HashMap<String, TenantBudget>>,
    accounts: Mutex<HashMap<Scope, Account>>,
    ledger: Ledger,
    /// Woken whenever a reservation is settled or released.
    settled: tokio::sync::Notify,
    /// See [`RESERVATION_WAIT`].
    wait: Duration,
    /// The shared book (PostgreSQL); `None`: the accounts above, in this process.
    #[cfg(feature = "postgres")]
    shared: Option<PgModelDb>,
}

impl Inner {
    fn new(ledger: Ledger, wait: Duration) -> Inner {
        Inner {
            tenants: Mutex::new(HashMap::new()),
            accounts: Mutex::new(HashMap::new()),
            ledger,
            settled: tokio::sync::Notify::new(),
            wait,
            #[cfg(feature = "postgres")]
            shared: None,
        }
    }
}

/// The budget book.
#[derive(Clone)]
pub struct Budgets {
    inner: Arc<Inner>,
}

/// Reserved spend; settle it with the real figure, or drop it to release. Only the
/// first settle or release counts.
pub struct Reservation {
    inner: Arc<Inner>,
    scopes: Vec<Scope>,
    cost: Cost,
    tokens: u64,
    done: bool,
    /// Its id in the shared book, when there is one.
    shared_id: Option<String>,
}

#[cfg(feature = "postgres")]
/// How long a reservation in the shared book counts unless settled: longer than any call
/// may take (`limits.request_timeout_s` is 600 s by default), so only a dead replica's run out.
pub const SHARED_RESERVATION_TTL: Duration = Duration::from_secs(900);

#[cfg(feature = "postgres")]
/// How often a call kept out by other replicas' reservations looks again.
const SHARED_POLL: Duration = Duration::from_millis(25);

/// How long a call whose reservation does not fit only because of other calls'
/// reservations waits for them to settle before it is refused.
pub const RESERVATION_WAIT: Duration = Duration::from_secs(30);

/// Why a reservation does not fit, if it does not: the first budget refusing it, and
/// whether it would fit once the reservations in flight on that budget settle at zero.
fn refusal(
    accounts: &HashMap<Scope, Account>,
    scoped: &[(Scope, BudgetLimits)],
    cost: Cost,
    tokens: u64,
) -> Option<(ModelError, bool)> {
    for (scope, limits) in scoped {
        let a = accounts.get(scope).copied().unwrap_or_default();
        if let Some(usd) = limits.usd {
            let limit = Cost::from_usd(usd).0;
            let committed = a.spent_cost.saturating_add(a.reserved_cost);
            if committed.saturating_add(cost.0) > limit {
                let error = ModelError::BudgetExceeded {
                    budget: scope.describe("USD"),
                    limit: format!("${usd:.6}"),
                    committed: format!(
                        "${:.6} (${:.6} spent, ${:.6} reserved)",
                        Cost(committed).usd(),
                        Cost(a.spent_cost).usd(),
                        Cost(a.reserved_cost).usd()
                    ),
                    needed: format!("${:.6}", cost.usd()),
                    scope: scope.owner(),
                };
                return Some((error, a.spent_cost.saturating_add(cost.0) <= limit));
            }
        }
        if let Some(limit) = limits.tokens {
            let committed = a.spent_tokens.saturating_add(a.reserved_tokens);
            if committed.saturating_add(tokens) > limit {
                let error = ModelError::BudgetExceeded {
                    budget: scope.describe("token"),
                    limit: format!("{limit} tokens"),
                    committed: format!(
                        "{committed} tokens ({} spent, {} reserved)",
                        a.spent_tokens, a.reserved_tokens
                    ),
                    needed: format!("{tokens} tokens"),
                    scope: scope.owner(),
                };
                return Some((error, a.spent_tokens.saturating_add(tokens) <= limit));
            }
        }
    }
    None
}

/// Midnight UTC starting `day` (days since the epoch).
fn day_start(day: u64) -> SystemTime {
    UNIX_EPOCH
        .checked_add(Duration::from_secs(day.saturating_mul(86_400)))
        .unwrap_or(UNIX_EPOCH)
}

fn today() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs() / 86_400)
        .unwrap_or(0)
}

impl Budgets {
    pub fn new(ledger: Ledger) -> Budgets {
        Budgets::with_wait(ledger, RESERVATION_WAIT)
    }

    /// As [`Budgets::new`], waiting at most `wait` for reservations in the way to settle.
    pub fn with_wait(ledger: Ledger, wait: Duration) -> Budgets {
        Budgets {
            inner: Arc::new(Inner::new(ledger, wait)),
        }
    }

    /// The book in the database replicas share (see the module docs).
    #[cfg(feature = "postgres")]
    pub fn shared(ledger: Ledger, db: PgModelDb, wait: Duration) -> Budgets {
        let mut inner = Inner::new(ledger, wait);
        inner.shared = Some(db);
        Budgets {
            inner: Arc::new(inner),
        }
    }

    pub fn set_tenant_budget(&self, tenant: &str, budget: TenantBudget) {
        self.inner
            .tenants
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(tenant.to_owned(), budget);
    }

    pub fn tenant_budget(&self, tenant: &str) -> TenantBudget {
        self.inner
            .tenants
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(tenant)
            .copied()
            .unwrap_or_default()
    }

    /// Reserves `cost` and `tokens` against every budget that applies, or names the first
    /// budget it does not fit in (after waiting, until `deadline` at most, when only other
    /// calls' reservations are in the way). An account not yet tracked is first seeded from the ledger
    /// (on the database thread, without holding the accounts' lock).
    pub async fn reserve(
        &self,
        tenant: &str,
        episode: &str,
        episode_limits: Option<BudgetLimits>,
        cost: Cost,
        tokens: u64,
        deadline: Option<std::time::Instant>,
    ) -> Result<Reservation, ModelError> {
        let tb = self.tenant_budget(tenant);
        let day = today();
        let mut scoped: Vec<(Scope, BudgetLimits)> = Vec::new();
        if !tb.daily.is_unlimited() {
            scoped.push((
                Scope::TenantDay {
                    tenant: tenant.to_owned(),
                    day,
                },
                tb.daily,
            ));
        }
        if !tb.total.is_unlimited() {
            scoped.push((
                Scope::TenantTotal {
                    tenant: tenant.to_owned(),
                },
                tb.total,
            ));
        }
        if let Some(l) = episode_limits.filter(|l| !l.is_unlimited()) {
            scoped.push((
                Scope::Episode {
                    tenant: tenant.to_owned(),
                    episode: episode.to_owned(),
                },
                l,
            ));
        }
        // The episode's own budget is checked first: when both refuse, the episode is done.
        scoped.sort_by_key(|(s, _)| s.owner() != BudgetScope::Episode);
        let mut until = tokio::time::Instant::now() + self.inner.wait;
        if let Some(d) = deadline {
            until = until.min(d.into());
        }
        #[cfg(feature = "postgres")]
        if let Some(db) = &self.inner.shared {
            return self.reserve_shared(db, scoped, cost, tokens, until).await;
        }
        let missing: Vec<Scope> = {
            let accounts = self.lock_accounts();
            scoped
                .iter()
                .map(|(s, _)| s)
                .filter(|s| !accounts.contains_key(*s))
                .cloned()
                .collect()
        };
        let mut seeds = Vec::with_capacity(missing.len());
        for scope in missing {
            let spent = self.inner.ledger.spent(&scope.filter()).await?;
            seeds.push((scope, spent));
        }
        {
            let mut accounts = self.lock_accounts();
            // Yesterday's daily accounts are done with.
            accounts.retain(|s, _| !matches!(s, Scope::TenantDay { day: d, .. } if *d < day));
            // A racing call may have seeded the same account meanwhile: the first seed
            // stays (it may carry spend settled since).
            for (scope, (spent_cost, spent_tokens)) in seeds {
                accounts.entry(scope).or_insert(Account {
                    spent_cost: spent_cost.0,
                    spent_tokens,
                    ..Default::default()
                });
            }
        }
        loop {
            // Registered before the check, so a settle between the check and the wait
            // is not missed.
            let settled = self.inner.settled.notified();
            tokio::pin!(settled);
            settled.as_mut().enable();
            let refusal = {
                let mut accounts = self.lock_accounts();
                match refusal(&accounts, &scoped, cost, tokens) {
                    None => {
                        for (scope, _) in &scoped {
                            if let Some(a) = accounts.get_mut(scope) {
                                a.reserved_cost = a.reserved_cost.saturating_add(cost.0);
                                a.reserved_tokens = a.reserved_tokens.saturating_add(tokens);
                            }
                        }
                        return Ok(Reservation {
                            inner: self.inner.clone(),
                            scopes: scoped.into_iter().map(|(s, _)| s).collect(),
                            cost,
                            tokens,
                            done: false,
                            shared_id: None,
                        });
                    }
                    Some(r) => r,
                }
            };
            // Only other calls' reservations are in the way: their settles may leave room
            // (they usually spend less than they reserved), so wait for them a while.
            if !refusal.1 || tokio::time::timeout_at(until, settled).await.is_err() {
                return Err(refusal.0);
            }
        }
    }

    #[cfg(feature = "postgres")]
    /// [`Budgets::reserve`] in the shared book: checked and written in one transaction,
    /// looked at again every [`SHARED_POLL`] while only reservations are in the way.
    async fn reserve_shared(
        &self,
        db: &PgModelDb,
        scoped: Vec<(Scope, BudgetLimits)>,
        cost: Cost,
        tokens: u64,
        until: tokio::time::Instant,
    ) -> Result<Reservation, ModelError> {
        let scoped = Arc::new(scoped);
        loop {
            let (pg, s, ledger) = (db.clone(), scoped.clone(), self.inner.ledger.clone());
            let attempt = db
                .db
                .run(async move { try_reserve(&pg, &ledger, &s, cost, tokens).await })
                .await
                .map_err(pg_error)?;
            let (error, would_fit) = match attempt {
                Ok(id) => {
                    return Ok(Reservation {
                        inner: self.inner.clone(),
                        scopes: scoped.iter().map(|(s, _)| s.clone()).collect(),
                        cost,
                        tokens,
                        done: false,
                        shared_id: Some(id),
                    });
                }
                Err(refused) => refused,
            };
            if !would_fit || tokio::time::Instant::now() + SHARED_POLL > until {
                return Err(error);
            }
            tokio::time::sleep(SHARED_POLL).await;
        }
    }

    fn lock_accounts(&self) -> std::sync::MutexGuard<'_, HashMap<Scope, Account>> {
        self.inner
            .accounts
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    /// Spent (settled) cost and tokens of a tenant's total account, if it is tracked.
    pub fn tenant_spent(&self, tenant: &str) -> Option<(Cost, u64)> {
        let accounts = self
            .inner
            .accounts
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        accounts
            .get(&Scope::TenantTotal {
                tenant: tenant.to_owned(),
            })
            .map(|a| (Cost(a.spent_cost), a.spent_tokens))
    }
}

impl Budgets {
    /// Drops the episode's account once the episode has left memory. One with spend still
    /// reserved (a call in flight) stays until a later call; the ledger has the rest, so a
    /// dropped account is rebuilt from it if the episode ever spends again.
    pub fn forget_episode(&self, tenant: &str, episode: &str) {
        let scope = Scope::Episode {
            tenant: tenant.to_owned(),
            episode: episode.to_owned(),
        };
        let mut accounts = self.lock_accounts();
        if accounts
            .get(&scope)
            .is_some_and(|a| a.reserved_cost == 0 && a.reserved_tokens == 0)
        {
            accounts.remove(&scope);
        }
    }

    /// Accounts held in memory (tenants' and episodes').
    pub fn accounts(&self) -> usize {
        self.lock_accounts().len()
    }
}

impl Reservation {
    pub fn estimate(&self) -> (Cost, u64) {
        (self.cost, self.tokens)
    }

    /// Replaces the reservation by what was really spent. Unknown figures (the provider
    /// did not report usage) are settled at the estimate.
    pub fn settle(&mut self, cost: Option<Cost>, tokens: Option<u64>) {
        let cost = cost.unwrap_or(self.cost).0;
        let tokens = tokens.unwrap_or(self.tokens);
        self.apply(cost, tokens);
    }

    /// A second reservation of the same estimate on the same accounts, admitted whatever
    /// the limits say: for spend already incurred at the provider (an abandoned attempt)
    /// that is settled once its figure is known.
    pub fn sibling(&self) -> Reservation {
        let mut accounts = self
            .inner
            .accounts
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        for s in &self.scopes {
            if let Some(a) = accounts.get_mut(s) {
                a.reserved_cost = a.reserved_cost.saturating_add(self.cost.0);
                a.reserved_tokens = a.reserved_tokens.saturating_add(self.tokens);
            }
        }
        // In the shared book the sibling has no row of its own: its spend is added when it
        // settles (while the abandoned answer is read, other replicas do not see it).
        Reservation {
            inner: self.inner.clone(),
            scopes: self.scopes.clone(),
            cost: self.cost,
            tokens: self.tokens,
            done: false,
            shared_id: self.shared_id.as_ref().map(|_| String::new()),
        }
    }

    /// Gives the reservation back (the call failed without using tokens).
    pub fn release(&mut self) {
        self.apply(0, 0);
    }

    fn apply(&mut self, cost: u64, tokens: u64) {
        if self.done {
            return;
        }
        self.done = true;
        #[cfg(feature = "postgres")]
        if let (Some(id), Some(db)) = (self.shared_id.take(), self.inner.shared.as_ref()) {
            let pg = db.clone();
            let keys: Vec<String> = self.scopes.iter().map(Scope::key).collect();
            db.write("budget settlement", async move {
                settle_shared(&pg, &id, &keys, cost, tokens).await
            });
            return;
        }
        let mut accounts = self
            .inner
            .accounts
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        for s in &self.scopes {
            if let Some(a) = accounts.get_mut(s) {
                a.reserved_cost = a.reserved_cost.saturating_sub(self.cost.0);
                a.reserved_tokens = a.reserved_tokens.saturating_sub(self.tokens);
                a.spent_cost = a.spent_cost.saturating_add(cost);
                a.spent_tokens = a.spent_tokens.saturating_add(tokens);
            }
        }
        drop(accounts);
        self.inner.settled.notify_waiters();
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.apply(0, 0);
    }
}

#[cfg(feature = "postgres")]
/// One attempt at a reservation in the shared book: its id, or why it does not fit (as
/// [`refusal`] says, on the figures read under the accounts' locks).
async fn try_reserve(
    db: &PgModelDb,
    ledger: &Ledger,
    scoped: &[(Scope, BudgetLimits)],
    cost: Cost,
    tokens: u64,
) -> Result<Result<String, (ModelError, bool)>, PgError> {
    let mut client = db.db.pool().get().await?;
    let tx = client.transaction().await?;
    let mut keys: Vec<String> = scoped.iter().map(|(s, _)| s.key()).collect();
    // Locked in one order by every replica: no deadlock between two calls' scopes.
    keys.sort();
    for k in &keys {
        tx.execute(
            "SELECT pg_advisory_xact_lock(hashtext('budget:' || $1))",
            &[k],
        )
        .await?;
    }
    let mut accounts = HashMap::new();
    for (scope, _) in scoped {
        let k = scope.key();
        let row = tx
            .query_opt(
                "SELECT spent_cost_pico, spent_tokens FROM budget_accounts WHERE scope = $1",
                &[&k],
            )
            .await?;
        let (spent_cost, spent_tokens) = match row {
            Some(r) => (r.try_get::<_, i64>(0)?, r.try_get::<_, i64>(1)?),
            None => {
                // First use: seeded from the ledger, as on one replica.
                let (c, t) = ledger
                    .spent(&scope.filter())
                    .await
                    .map_err(|e| PgError::setup("seeding the budget account from the ledger", e))?;
                let (c, t) = (
                    i64::try_from(c.0).unwrap_or(i64::MAX),
                    i64::try_from(t).unwrap_or(i64::MAX),
                );
                tx.execute(
                    "INSERT INTO budget_accounts (scope, spent_cost_pico, spent_tokens)
                     VALUES ($1, $2, $3)",
                    &[&k, &c, &t],
                )
                .await?;
                (c, t)
            }
        };
        tx.execute(
            "DELETE FROM budget_reservations WHERE scope = $1 AND expires_at < clock_timestamp()",
            &[&k],
        )
        .await?;
        let reserved = tx
            .query_one(
                "SELECT CAST(COALESCE(SUM(cost_pico), 0) AS BIGINT),
                        CAST(COALESCE(SUM(tokens), 0) AS BIGINT)
                 FROM budget_reservations WHERE scope = $1",
                &[&k],
            )
            .await?;
        let u = |v: i64| u64::try_from(v).unwrap_or(0);
        accounts.insert(
            scope.clone(),
            Account {
                spent_cost: u(spent_cost),
                spent_tokens: u(spent_tokens),
                reserved_cost: u(reserved.try_get(0)?),
                reserved_tokens: u(reserved.try_get(1)?),
            },
        );
    }
    if let Some(refused) = refusal(&accounts, scoped, cost, tokens) {
        // Dropped unfinished: rolled back.
        return Ok(Err(refused));
    }
    let id = uuid::Uuid::new_v4().simple().to_string();
    let ttl = SHARED_RESERVATION_TTL.as_secs_f64();
    let (c, t) = (
        i64::try_from(cost.0).unwrap_or(i64::MAX),
        i64::try_from(tokens).unwrap_or(i64::MAX),
    );
    for k in &keys {
        tx.execute(
            "INSERT INTO budget_reservations (id, scope, cost_pico, tokens, expires_at)
             VALUES ($1, $2, $3, $4, clock_timestamp() + make_interval(secs => $5))",
            &[&id, k, &c, &t, &ttl],
        )
        .await?;
    }
    tx.commit().await?;
    Ok(Ok(id))
}

#[cfg(feature = "postgres")]
/// Moves a reservation into its accounts' spend (or gives it back, at zero) in one
/// transaction.
async fn settle_shared(
    db: &PgModelDb,
    id: &str,
    keys: &[String],
    cost: u64,
    tokens: u64,
) -> Result<(), PgError> {
    let mut client = db.db.pool().get().await?;
    let tx = client.transaction().await?;
    tx.execute("DELETE FROM budget_reservations WHERE id = $1", &[&id])
        .await?;
    let (c, t) = (
        i64::try_from(cost).unwrap_or(i64::MAX),
        i64::try_from(tokens).unwrap_or(i64::MAX),
    );
    if c > 0 || t > 0 {
        for k in keys {
            tx.execute(
                "UPDATE budget_accounts SET spent_cost_pico = spent_cost_pico + $2,
                     spent_tokens = spent_tokens + $3
                 WHERE scope = $1",
                &[k, &c, &t],
            )
            .await?;
        }
    }
    tx.commit().await?;
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::model::database::ModelDb;

    fn budgets() -> (tempfile::TempDir, Budgets) {
        let dir = tempfile::tempdir().unwrap();
        let b = Budgets::with_wait(
            Ledger::new(ModelDb::open(dir.path()).unwrap()),
            Duration::from_millis(100),
        );
        (dir, b)
    }

    #[tokio::test]
    async fn reserve_settle_and_exhaust() {
        let (_d, b) = budgets();
        b.set_tenant_budget(
            "t",
            TenantBudget {
                total: BudgetLimits {
                    usd: Some(1.0),
                    tokens: None,
                },
                ..Default::default()
            },
        );
        let mut r = b
            .reserve("t", "e", None, Cost::from_usd(0.4), 10, None)
            .await
            .unwrap();
        // 0.8 committed with this one, under 1.0: admitted.
        let mut r2 = b
            .reserve("t", "e", None, Cost::from_usd(0.4), 10, None)
            .await
            .unwrap();
        // 1.2 with this one: it does not fit, refused naming the budget and its owner.
        let err = b
            .reserve("t", "e", None, Cost::from_usd(0.4), 10, None)
            .await
            .err()
            .unwrap();
        assert!(
            err.to_string().contains("tenant \"t\" total USD budget"),
            "{err}"
        );
        assert!(!err.episode_budget_spent());
        r.settle(Some(Cost::from_usd(0.1)), Some(5));
        r2.release();
        assert_eq!(b.tenant_spent("t"), Some((Cost::from_usd(0.1), 5)));
        b.reserve("t", "e", None, Cost::from_usd(0.6), 10, None)
            .await
            .unwrap()
            .release();
        // 0.1 spent + 0.95 does not fit in 1.0.
        assert!(
            b.reserve("t", "e", None, Cost::from_usd(0.95), 10, None)
                .await
                .is_err()
        );
    }

    #[tokio::test]
    async fn episode_token_budget_and_drop_releases() {
        let (_d, b) = budgets();
        let lim = Some(BudgetLimits {
            usd: None,
            tokens: Some(100),
        });
        assert!(
            b.reserve("t", "e", lim, Cost::ZERO, 101, None)
                .await
                .is_err()
        );
        {
            let _r = b
                .reserve("t", "e", lim, Cost::ZERO, 60, None)
                .await
                .unwrap();
            let err = b
                .reserve("t", "e", lim, Cost::ZERO, 60, None)
                .await
                .err()
                .unwrap();
            assert!(
                err.to_string().contains("episode \"e\" token budget"),
                "{err}"
            );
            assert!(err.episode_budget_spent());
        }
        // Dropped unresolved: released.
        b.reserve("t", "e", lim, Cost::ZERO, 1, None)
            .await
            .unwrap()
            .settle(None, Some(100));
        assert!(b.reserve("t", "e", lim, Cost::ZERO, 1, None).await.is_err());
        // Another episode has its own account.
        assert!(b.reserve("t", "e2", lim, Cost::ZERO, 1, None).await.is_ok());
    }

    #[tokio::test]
    async fn a_call_kept_out_by_reservations_waits_for_them_to_settle() {
        let (_d, b) = budgets();
        let lim = Some(BudgetLimits {
            usd: None,
            tokens: Some(100),
        });
        let mut r = b
            .reserve("t", "e", lim, Cost::ZERO, 80, None)
            .await
            .unwrap();
        let settle = tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(20)).await;
            r.settle(None, Some(30));
        });
        // Admitted once the first settles at 30 (30 + 60 fits in 100).
        b.reserve("t", "e", lim, Cost::ZERO, 60, None)
            .await
            .unwrap()
            .release();
        settle.await.unwrap();
        // What is spent leaves no room: refused at once, without waiting.
        let started = std::time::Instant::now();
        assert!(
            b.reserve("t", "e", lim, Cost::ZERO, 71, None)
                .await
                .is_err()
        );
        assert!(started.elapsed() < Duration::from_millis(50));
    }

    #[tokio::test]
    async fn the_episode_budget_is_named_when_both_refuse() {
        let (_d, b) = budgets();
        b.set_tenant_budget(
            "t",
            TenantBudget {
                total: BudgetLimits {
                    usd: None,
                    tokens: Some(10),
                },
                ..Default::default()
            },
        );
        let lim = Some(BudgetLimits {
            usd: None,
            tokens: Some(10),
        });
        let err = b
            .reserve("t", "e", lim, Cost::ZERO, 20, None)
            .await
            .err()
            .unwrap();
        assert!(err.episode_budget_spent(), "{err}");
        let err = b
            .reserve("t", "e", None, Cost::ZERO, 20, None)
            .await
            .err()
            .unwrap();
        assert!(!err.episode_budget_spent(), "{err}");
    }
}
