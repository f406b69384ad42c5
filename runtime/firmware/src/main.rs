//! strider's controller as firmware for a Cortex-M4F (QEMU `mps2-an386`).
//!
//! - The bus is UART0 (CMSDK APB UART at 0x4000_4000) with the serial framing of
//!   `runtime/PROTOCOL.md`; UART1 (0x4000_5000) carries a text log for the host.
//! - The policy blob is read in place from flash at [`BLOB_ADDR`], where QEMU's loader
//!   device writes it at boot (`-device loader,file=BLOB,addr=0x00100000,force-raw=on`), so
//!   one firmware image runs any blob.
//! - The control clock is SysTick on the core clock (25 MHz on this board), extended to 64
//!   bits by its wrap interrupt. The controller is the runtime's sans-IO [`Controller`],
//!   ticking on complete sensor sets with the blob's period as the fallback.
//! - No heap; the controller and its workspace live in a static.
//! - Bus bytes are taken by UART0's RX interrupt into a ring buffer; the main loop decodes
//!   them, runs the controller and sleeps (WFI) when there is nothing to do.
//!
//! The log (UART1), one line each:
//! - `boot blob=ADDR+LEN firmware_flash=N static_ram=N macs=N model=NAME`
//! - `calib insns=N systicks=N` — a loop of known instruction count, timed by SysTick, so
//!   the host turns SysTick counts into instructions under `qemu -icount`;
//! - `selftest ok|failed systicks=N` — one tick on a synthetic standing pose at boot;
//! - `probe CASE ROBOT GROUND BITS…` — the policy's actions (f32 bits, hex) on each of the
//!   runtime's probe observations (`model::probe_for`), then `probe done`;
//! - `tick N systicks=N policy=0|1` — each controller tick's duration (the `poll` that ran
//!   it) and whether it ran the policy (1) or the safe state (0);
//! - `stack high_water=N rx_overflow=N` — after ticks 1, 2 and every 125th: stack painting's high-water
//!   mark, and bus bytes lost to a full receive buffer;
//! - `error ...` — the blob did not load.
#![no_std]
#![no_main]

use core::cell::RefCell;
use core::fmt::Write as _;
use core::mem::MaybeUninit;
use core::ptr::{addr_of, addr_of_mut, read_volatile, write_volatile};
use core::sync::atomic::{AtomicU32, Ordering};
use cortex_m::interrupt::{self, Mutex};
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::{entry, exception};
use heapless::Deque;
use strider_runtime::blob::{Policy, MAX_ACTIONS, MAX_OBS};
use strider_runtime::controller::{Controller, ControllerConfig, TickMode};
use strider_runtime::model::{probe_for, PROBE_CASES};
use strider_runtime::protocol::{encode_serial, Message, SerialDecoder, MAX_SERIAL_FRAME};

/// Where the policy blob sits in flash.
const BLOB_ADDR: usize = strider_runtime::blob::FIRMWARE_BLOB_ADDRESS as usize;
/// Most bytes a blob may take there (to the end of the board's code memory).
const BLOB_MAX: usize = 0x0030_0000;
/// SysTick's clock on mps2-an386 (the board's SYSCLK), Hz.
const CORE_HZ: u64 = 25_000_000;
/// SysTick reload: a wrap (and its interrupt) every 1 ms. Frequent interrupts also return
/// QEMU's vCPU to its main loop often, which is when it moves UART bytes.
const RELOAD: u32 = (CORE_HZ / 1000) as u32 - 1;
/// The stack paint pattern.
const PAINT: u32 = 0xA5A5_A5A5;

/// A CMSDK APB UART.
struct Uart(usize);

impl Uart {
    const DATA: usize = 0x00;
    const STATE: usize = 0x04;
    const CTRL: usize = 0x08;
    const INTCLEAR: usize = 0x0C;
    const BAUDDIV: usize = 0x10;

    /// Enables TX and RX, and the RX interrupt if `rx_irq`.
    fn init(&self, rx_irq: bool) {
        let ctrl = 0b11 | if rx_irq { 1 << 3 } else { 0 };
        // SAFETY: the UART's registers on this board; nothing else touches them.
        unsafe {
            write_volatile((self.0 + Self::BAUDDIV) as *mut u32, 16);
            write_volatile((self.0 + Self::CTRL) as *mut u32, ctrl);
        }
    }

    /// Acknowledges the RX interrupt.
    fn clear_rx_irq(&self) {
        // SAFETY: as in `init`.
        unsafe { write_volatile((self.0 + Self::INTCLEAR) as *mut u32, 1 << 1) };
    }

    fn write(&self, bytes: &[u8]) {
        for &b in bytes {
            // SAFETY: as in `init`.
            unsafe {
                while read_volatile((self.0 + Self::STATE) as *const u32) & 1 != 0 {}
                write_volatile((self.0 + Self::DATA) as *mut u32, b as u32);
            }
        }
    }

    fn read(&self) -> Option<u8> {
        // SAFETY: as in `init`.
        unsafe {
            if read_volatile((self.0 + Self::STATE) as *const u32) & 2 != 0 {
                Some(read_volatile((self.0 + Self::DATA) as *const u32) as u8)
            } else {
                None
            }
        }
    }
}

impl core::fmt::Write for Uart {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        Uart::write(self, s.as_bytes());
        Ok(())
    }
}

const BUS: Uart = Uart(0x4000_4000);
const LOG: Uart = Uart(0x4000_5000);
/// UART0's RX interrupt on mps2-an386.
const BUS_RX_IRQ: i16 = 0;

/// Bytes received by the interrupt handler, for the main loop. The UART holds one byte,
/// so they are taken at once in the interrupt and the main loop sleeps (WFI) in between:
/// polling the UART instead would also keep QEMU's vCPU contending for its device lock.
static RX: Mutex<RefCell<Deque<u8, 1024>>> = Mutex::new(RefCell::new(Deque::new()));
/// Bytes lost because `RX` was full.
static RX_OVERFLOW: AtomicU32 = AtomicU32::new(0);

#[exception]
unsafe fn DefaultHandler(irqn: i16) {
    if irqn == BUS_RX_IRQ {
        BUS.clear_rx_irq();
        while let Some(b) = BUS.read() {
            let full = interrupt::free(|cs| RX.borrow(cs).borrow_mut().push_back(b).is_err());
            if full {
                RX_OVERFLOW.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// Enables interrupt `irq` in the NVIC.
fn nvic_enable(irq: u16) {
    #[derive(Clone, Copy)]
    struct Irq(u16);
    // SAFETY: the number is the board's and `Irq` only reports it.
    unsafe impl cortex_m::interrupt::InterruptNumber for Irq {
        fn number(self) -> u16 {
            self.0
        }
    }
    // SAFETY: the handler above is ready before the interrupt is unmasked.
    unsafe { cortex_m::peripheral::NVIC::unmask(Irq(irq)) };
}

/// SysTick wraps (every `RELOAD + 1` core cycles).
static WRAPS: AtomicU32 = AtomicU32::new(0);

#[exception]
fn SysTick() {
    WRAPS.fetch_add(1, Ordering::Relaxed);
}

/// Core cycles since boot, from SysTick and its wrap count.
fn systicks() -> u64 {
    loop {
        let w = WRAPS.load(Ordering::Relaxed);
        let v = cortex_m::peripheral::SYST::get_current();
        // A wrap between the two reads shows as a changed count: read again.
        if WRAPS.load(Ordering::Relaxed) == w {
            return w as u64 * (RELOAD as u64 + 1) + (RELOAD - v) as u64;
        }
    }
}

fn now_us() -> u64 {
    systicks() * 1_000_000 / CORE_HZ
}

/// Runs exactly `2 × n + 1` instructions (plus the call), for calibration.
#[inline(never)]
fn spin(n: u32) {
    // SAFETY: a register-only loop.
    unsafe {
        core::arch::asm!(
            "1:",
            "subs {0}, {0}, #1",
            "bne 1b",
            inout(reg) n => _,
            options(nomem, nostack)
        );
    }
}

extern "C" {
    static mut __sheap: u32;
    static _stack_start: u32;
    static __sdata: u32;
    static __edata: u32;
    static __sidata: u32;
}

/// Paints the free stack below the current stack pointer.
fn paint_stack() {
    let bottom = addr_of_mut!(__sheap) as usize;
    let sp = cortex_m::register::msp::read() as usize;
    let mut p = bottom;
    // Stop 64 bytes short of the live frame.
    while p + 64 < sp {
        // SAFETY: between the end of static data and the stack pointer nothing lives.
        unsafe { write_volatile(p as *mut u32, PAINT) };
        p += 4;
    }
}

/// Bytes of stack ever used: from the top down to the lowest overwritten paint word.
fn stack_high_water() -> usize {
    let bottom = addr_of_mut!(__sheap) as usize;
    let top = addr_of!(_stack_start) as usize;
    let mut p = bottom;
    // SAFETY: reads of RAM between static data and the stack top.
    while p < top && unsafe { read_volatile(p as *const u32) } == PAINT {
        p += 4;
    }
    top - p
}

static mut CONTROLLER: MaybeUninit<Controller<'static>> = MaybeUninit::uninit();

#[entry]
fn main() -> ! {
    paint_stack();
    let mut log = LOG;
    BUS.init(true);
    log.init(false);
    let mut cp = match cortex_m::Peripherals::take() {
        Some(p) => p,
        None => halt(&mut log, "peripherals taken"),
    };
    cp.SYST.set_clock_source(SystClkSource::Core);
    cp.SYST.set_reload(RELOAD);
    cp.SYST.clear_current();
    cp.SYST.enable_interrupt();
    cp.SYST.enable_counter();

    let blob = load_blob(&mut log);
    let len = blob.len();
    let policy = match Policy::from_bytes(blob) {
        Ok(p) => p,
        Err(e) => {
            let _ = writeln!(log, "error invalid policy blob: {e}");
            halt(&mut log, "cannot run without a policy")
        }
    };
    let static_ram = addr_of_mut!(__sheap) as usize - 0x2000_0000;
    // Linker symbols; only their addresses are used.
    let firmware_flash =
        addr_of!(__sidata) as usize + (addr_of!(__edata) as usize - addr_of!(__sdata) as usize);
    let _ = writeln!(
        log,
        "boot blob=0x{BLOB_ADDR:08x}+{len} firmware_flash={firmware_flash} static_ram={static_ram} macs={} model={:?}",
        strider_runtime::model::macs(&policy),
        policy.manifest.arch.model
    );
    calibrate(&mut log);

    let mut cfg = ControllerConfig::for_period(policy.manifest.control_period_us);
    cfg.tick = TickMode::SensorSet;
    // A UART carries a sensor set as ~100 bytes one at a time, and QEMU's emulated UART
    // moves a byte per ~85 µs here: wait up to 4 periods for a set to complete.
    cfg.set_wait_us = 4 * policy.manifest.control_period_us as u64;
    cfg.heartbeat_us = 0;
    // SAFETY: written here, before any reference to it exists; main never returns.
    let ctrl = build_controller(
        unsafe { &mut *addr_of_mut!(CONTROLLER) },
        policy.clone(),
        cfg,
    );
    self_test(ctrl, &policy, &mut log);
    probe(ctrl, &policy, &mut log);
    // Start clean, with heartbeats (the first one tells the robot we are up).
    cfg.heartbeat_us = ControllerConfig::for_period(policy.manifest.control_period_us).heartbeat_us;
    // SAFETY: the first controller's reference is not used again, and it holds nothing that
    // needs dropping (a policy view over flash and fixed-size buffers).
    let ctrl = build_controller(unsafe { &mut *addr_of_mut!(CONTROLLER) }, policy, cfg);
    serve(ctrl, &mut log)
}

/// Builds the controller in `slot`: out of line, so that its workspace is written where
/// it lives and not built on the stack first.
#[inline(never)]
fn build_controller(
    slot: &'static mut MaybeUninit<Controller<'static>>,
    policy: Policy<'static>,
    cfg: ControllerConfig,
) -> &'static mut Controller<'static> {
    slot.write(Controller::new(policy, cfg, now_us()))
}

/// The policy blob QEMU's loader wrote into flash at `BLOB_ADDR` (its header's magic and
/// length checked); halts when there is none.
fn load_blob(log: &mut Uart) -> &'static [u8] {
    // SAFETY: QEMU's loader wrote the blob here; flash is read-only for the program.
    let flash: &'static [u8] = unsafe { core::slice::from_raw_parts(BLOB_ADDR as *const u8, 24) };
    let len = match flash.get(16..20) {
        Some(b) => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize,
        None => 0,
    };
    if flash.get(..4) != Some(b"STRD") || len > BLOB_MAX {
        halt(log, "no policy blob in flash at 0x00100000");
    }
    // SAFETY: as above, `len` bounded by the flash region.
    let blob: &'static [u8] = unsafe { core::slice::from_raw_parts(BLOB_ADDR as *const u8, len) };
    blob
}

/// Logs instructions per SysTick count: loops of known instruction count, timed.
fn calibrate(log: &mut Uart) {
    for n in [500_000u32, 500_000, 2_000_000] {
        let t0 = systicks();
        spin(n);
        let t1 = systicks();
        let _ = writeln!(log, "calib insns={} systicks={}", 2 * n as u64 + 1, t1 - t0);
    }
}

/// One tick on a synthetic standing pose must run the policy (halts otherwise). It also
/// warms QEMU's translation cache, so the first real cycle is not slow.
fn self_test(ctrl: &mut Controller<'static>, policy: &Policy<'static>, log: &mut Uart) {
    let t0 = systicks();
    let now = now_us();
    ctrl.on_message(
        Message::TaskSelect {
            robot: 0,
            ground: 0,
        },
        now,
    );
    for joint in 0..policy.manifest.arch.action_dim as u8 {
        ctrl.on_message(
            Message::JointSensor {
                joint,
                angle: 0.0,
                velocity: 0.0,
            },
            now,
        );
    }
    ctrl.on_message(
        Message::BasePose {
            z: 1.25,
            pitch: 0.0,
        },
        now,
    );
    ctrl.on_message(Message::BaseVelocity { vx: 0.0, vz: 0.0 }, now);
    ctrl.on_message(Message::BaseRate { pitch_rate: 0.0 }, now);
    while ctrl.poll(now).is_some() {}
    let passed = ctrl.counters().policy_ticks == 1;
    let _ = writeln!(
        log,
        "selftest {} systicks={}",
        if passed { "ok" } else { "failed" },
        systicks() - t0
    );
    if !passed {
        halt(log, "self-test failed");
    }
}

/// Probe vectors: the policy on fixed observations, every action's bits to the log, for
/// the host to check against its own forward pass (`trainer/tests/hil.rs`).
fn probe(ctrl: &mut Controller<'static>, policy: &Policy<'static>, log: &mut Uart) {
    for case in 0..PROBE_CASES {
        let mut buf = [0.0f32; MAX_OBS];
        let (robot, ground, len) = probe_for(policy, case, &mut buf);
        let obs = buf.get(..len).unwrap_or(&[]);
        let mut action = [0.0f32; MAX_ACTIONS];
        let _ = write!(log, "probe {case} {robot} {ground}");
        match ctrl.evaluate(obs, robot, ground, &mut action) {
            Ok(n) => {
                for a in action.get(..n).unwrap_or(&[]) {
                    let _ = write!(log, " {:08x}", a.to_bits());
                }
                let _ = writeln!(log);
            }
            Err(e) => {
                let _ = writeln!(log, " error {e}");
            }
        }
    }
    let _ = writeln!(log, "probe done");
}

/// Serves the bus forever: received bytes into the controller, its messages out, each tick
/// logged; sleeps until the next byte or SysTick.
#[inline(never)]
fn serve(ctrl: &mut Controller<'static>, log: &mut Uart) -> ! {
    let mut decoder = SerialDecoder::new();
    let mut frame = [0u8; MAX_SERIAL_FRAME];
    nvic_enable(BUS_RX_IRQ as u16);
    loop {
        while let Some(b) = interrupt::free(|cs| RX.borrow(cs).borrow_mut().pop_front()) {
            match decoder.feed(b) {
                Some(Ok(msg)) => ctrl.on_message(msg, now_us()),
                Some(Err(_)) => ctrl.on_rejected_frame(),
                None => {}
            }
        }
        let now = now_us();
        loop {
            let before = ctrl.counters();
            let t0 = systicks();
            let Some(msg) = ctrl.poll(now) else { break };
            let dt = systicks() - t0;
            if let Ok(n) = encode_serial(&msg, &mut frame) {
                BUS.write(frame.get(..n).unwrap_or(&[]));
            }
            let after = ctrl.counters();
            if after.ticks != before.ticks {
                let ran = u8::from(after.policy_ticks != before.policy_ticks);
                let ticks_now = after.ticks;
                let _ = writeln!(log, "tick {ticks_now} systicks={dt} policy={ran}");
                if ticks_now <= 2 || ticks_now % 125 == 0 {
                    let _ = writeln!(
                        log,
                        "stack high_water={} rx_overflow={}",
                        stack_high_water(),
                        RX_OVERFLOW.load(Ordering::Relaxed)
                    );
                }
            }
        }
        // Sleep until the next byte or SysTick (1 ms), unless a byte is already waiting.
        interrupt::free(|cs| {
            if RX.borrow(cs).borrow().is_empty() {
                cortex_m::asm::wfi();
            }
        });
    }
}

fn halt(log: &mut Uart, why: &str) -> ! {
    let _ = writeln!(log, "error {why}");
    loop {
        cortex_m::asm::wfi();
    }
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    let mut log = LOG;
    let _ = writeln!(log, "error panic: {info}");
    loop {
        cortex_m::asm::wfi();
    }
}
